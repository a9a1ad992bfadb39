//! landing-rig's ground side: the world, the built-in vehicle and the links it serves.

pub mod bench;
pub mod camera;
pub mod config;
pub mod console;
pub mod error;
pub mod eval;
pub mod hil;
pub mod junit;
pub mod landing;
pub mod process_group;
pub mod link;
pub mod record;
pub mod review;
pub mod run;
pub mod scenario;
pub mod sensors;
pub mod serve;
pub mod sweep;
pub mod vehicle;
pub mod world;

pub use error::{Error, Result};
