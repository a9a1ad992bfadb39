//! landing-rig's ground side: the world, the built-in vehicle and the links it serves.

pub mod bench;
pub mod camera;
pub mod config;
pub mod error;
pub mod link;
pub mod run;
pub mod vehicle;
pub mod world;

pub use error::{Error, Result};
