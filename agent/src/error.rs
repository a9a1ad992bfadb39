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
    /// An image file the agent cannot read; `why` says what it expected.
    #[error("{}: {why}", path.display())]
    ImageFile { path: std::path::PathBuf, why: String },
    /// The camera helper beside the agent would not start.
    #[error("the camera helper {}: {source} (it is built beside the agent: cargo build --release)", path.display())]
    CameraHelper { path: std::path::PathBuf, source: std::io::Error },
    #[error(transparent)]
    Contract(#[from] vision_contract::Error),
    /// A configuration file or command-line value is bad; the message names it.
    #[error("{0}")]
    Config(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
