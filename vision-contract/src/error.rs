//! The contract crate's one error type.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {}{source}", text_hint(.source))]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file did not parse; the message names line, column and field.
    #[error("{file}: {message}")]
    Toml { file: PathBuf, message: String },
    /// A value is out of range or inconsistent.
    #[error("{file}: field `{field}`: expected {expected}")]
    Invalid { file: PathBuf, field: String, expected: String },
    /// The frame stream broke its own rules.
    #[error("frame stream: {0}")]
    Protocol(#[from] crate::stream::ProtocolError),
    /// The frame stream's transport failed.
    #[error("frame stream transport: {0}")]
    Transport(#[source] std::io::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Said before an I/O error of reading a file as text that is not UTF-8, whose own words
/// ("stream did not contain valid UTF-8") do not say that text was expected.
pub fn text_hint(e: &std::io::Error) -> &'static str {
    if e.kind() == std::io::ErrorKind::InvalidData { "expected a UTF-8 text file: " } else { "" }
}

pub(crate) fn invalid(file: &std::path::Path, field: impl Into<String>, expected: impl Into<String>) -> Error {
    Error::Invalid { file: file.to_path_buf(), field: field.into(), expected: expected.into() }
}

pub(crate) fn load_toml<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    parse_toml(&text, path)
}

pub(crate) fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, path: &std::path::Path) -> Result<T> {
    toml::from_str(text).map_err(|e| Error::Toml { file: path.to_path_buf(), message: e.to_string() })
}

/// An error and its causes on one line, each cause said once: the crates' errors end
/// with their source's text already ("FILE: No such file or directory"), which
/// anyhow's `{:#}` would say again. Both binaries print their last error with it.
pub fn one_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let said = c.to_string();
        if !text.ends_with(&said) {
            text = format!("{text}: {said}");
        }
        cause = c.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{0}: reading")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn each_cause_is_said_once_and_the_new_ones_are_added() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory");
        let repeats = Error::Io { path: "a.toml".into(), source: io() };
        assert_eq!(one_line(&repeats), "a.toml: No such file or directory");
        assert_eq!(one_line(&Outer(io())), "No such file or directory: reading: No such file or directory");
    }
}
