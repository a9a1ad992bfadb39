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
    /// A file the user named (on the command line, or in a file they named) could not
    /// be read: bad input, unlike `Io`.
    #[error("{path}: {}{source}", vision_contract::error::text_hint(.source))]
    Input {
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
    /// A command-line flag's value is out of range or unusable: bad input, named by the
    /// flag as the user typed it.
    #[error("{flag} {value}: expected {expected}")]
    Flag { flag: String, value: String, expected: String },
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
    /// Whether the user's input is at fault (a file, a field, a value), so the command
    /// line exits 2; otherwise the rig failed at run time (I/O, a port in use, the
    /// record unwritable, a peer gone) and it exits 1.
    pub fn is_bad_input(&self) -> bool {
        match self {
            Error::Input { .. } | Error::Toml { .. } | Error::Invalid { .. } | Error::Flag { .. } | Error::Csv { .. } => true,
            Error::Contract(e) => matches!(e, vision_contract::Error::Toml { .. } | vision_contract::Error::Invalid { .. } | vision_contract::Error::Io { .. }),
            Error::Io { .. } | Error::Record { .. } | Error::Render(_) | Error::Junit(_) | Error::Address { .. } => false,
        }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// A file the user named could not be read.
    pub fn input(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Input { path: path.into(), source }
    }

    /// A flag's value is refused; a number is shown as typed (1e308, not 309 digits).
    pub fn flag(flag: &str, value: impl std::fmt::Display, expected: impl Into<String>) -> Self {
        let value = value.to_string();
        let value = match value.parse::<f64>() {
            Ok(v) if v.is_finite() && v.abs() >= 1e9 => format!("{v:e}"),
            _ => value,
        };
        Self::Flag { flag: flag.into(), value, expected: expected.into() }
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
