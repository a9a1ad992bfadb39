//! landing-rig's ground side: the world, the built-in vehicle and the links it serves.

pub mod error;
pub mod world;

pub use error::{Error, Result};
