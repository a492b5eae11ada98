//! The one error type of the crate. Every message says what is wrong and, where it helps, what to do.

use std::path::PathBuf;

/// Everything that can go wrong while reading, traversing or writing a scene.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A JSON document (glTF, tileset, subtree, feature table) did not parse.
    #[error("{what}: invalid JSON: {source}; fix or re-export the file")]
    Json {
        what: String,
        #[source]
        source: serde_json::Error,
    },
    /// The bytes break the format's rules (truncated file, lying length, index out of range, ...).
    #[error("{what}: {msg}")]
    Malformed { what: String, msg: String },
    /// Valid input that uses something this crate does not implement.
    #[error("{what}: {feature} is not supported; {hint}")]
    Unsupported {
        what: String,
        feature: String,
        hint: String,
    },
    /// A URI that would leave the scene's folder (`..` past the root, an absolute path, a scheme).
    #[error("{what}: URI {uri:?} leaves the scene folder; only relative paths inside it are followed or written")]
    UnsafePath { what: String, uri: String },
    /// External tilesets that reference each other in a loop.
    #[error("external tileset cycle: {chain}; break the loop in one of these files")]
    Cycle { chain: String },
    /// An image that could not be decoded or encoded.
    #[error("{what}: image: {source}")]
    Image {
        what: String,
        #[source]
        source: image::ImageError,
    },
    /// The texture callback given to `copy` refused an image.
    #[error("texture callback failed on {what}: {source}")]
    Callback {
        what: String,
        #[source]
        source: crate::scene::CallbackError,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn malformed(what: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Malformed {
            what: what.into(),
            msg: msg.into(),
        }
    }

    pub(crate) fn unsupported(
        what: impl Into<String>,
        feature: impl Into<String>,
        hint: impl Into<String>,
    ) -> Self {
        Error::Unsupported {
            what: what.into(),
            feature: feature.into(),
            hint: hint.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn json(what: impl Into<String>, source: serde_json::Error) -> Self {
        Error::Json {
            what: what.into(),
            source,
        }
    }
}
