//! What the rig and the agent agree on: the landing pad's layout, the camera model,
//! and the frame stream that carries rendered frames to the agent and its answers back.
//! Both sides read the same files through these types, so they cannot drift apart.

pub mod camera;
pub mod error;
pub mod pad;
pub mod stream;
pub mod stream_io;
pub mod telemetry;
pub mod vehicle;

pub use error::{Error, Result};
