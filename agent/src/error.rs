//! The agent library's one error type.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("AprilTag detector: {0}")]
    Detector(String),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("image of {width}x{height} with stride {stride} and {len} bytes: expected stride >= width and stride * height bytes")]
    BadImage { width: usize, height: usize, stride: usize, len: usize },
    #[error("window {window:?} of an image of {width}x{height}: expected a non-empty window inside the image")]
    BadWindow { window: crate::detect::Window, width: usize, height: usize },
    #[error(transparent)]
    Contract(#[from] vision_contract::Error),
    /// A configuration file or command-line value is bad; the message names it.
    #[error("{0}")]
    Config(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
