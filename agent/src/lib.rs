//! The onboard precision-landing agent under test: the method of Salagame, Govindraj and
//! Omkar (AprilTag bundles, PID velocity control, two-stage descent, climb when the pad
//! is lost). It depends on nothing of the rig: only the shared contracts.

pub mod bench;
pub mod config;
pub mod detect;
pub mod error;
pub mod estimate;
pub mod image_file;
pub mod mission;
pub mod pid;
pub mod pipeline;
pub mod pose;
pub mod runtime;

pub use error::{Error, Result};
