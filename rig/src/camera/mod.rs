//! The downward camera: tag bitmaps and the renderer of what the camera sees.

pub mod capture;
pub mod cli;
mod expose;
mod maps;
pub mod render;
mod sample;
pub mod worker;
pub mod tags;
