//! The rig library's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in the rig library. Each variant names the file, the
/// field and what was expected, so a user can fix bad input without reading code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A TOML file did not parse or did not match its schema. `message` comes from the
    /// parser and already names the line, column and field.
    #[error("{file}: {message}")]
    Toml { file: PathBuf, message: String },
    /// A value parsed but is out of range or inconsistent with another value.
    #[error("{file}: field `{field}`: expected {expected}")]
    Invalid {
        file: PathBuf,
        field: String,
        expected: String,
    },
    /// A row of a CSV data file is malformed.
    #[error("{file}: line {line}: {message}")]
    Csv {
        file: PathBuf,
        line: u64,
        message: String,
    },
    /// The run's MCAP file could not be written or read.
    #[error("{path}: MCAP: {message}")]
    Record { path: PathBuf, message: String },
    /// The renderer (OpenCV) failed.
    #[error("render: {0}")]
    Render(String),
    /// A contract file (pad layout, camera model) or the frame stream failed.
    #[error(transparent)]
    Contract(#[from] vision_contract::Error),
    /// The JUnit report could not be written out.
    #[error("JUnit report: {0}")]
    Junit(String),
    /// A network address could not be used.
    #[error("address {address}: {message}")]
    Address { address: String, message: String },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub fn invalid(
        file: impl Into<PathBuf>,
        field: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        Self::Invalid {
            file: file.into(),
            field: field.into(),
            expected: expected.into(),
        }
    }
}
