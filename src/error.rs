//! The library's one error type.

use std::path::PathBuf;

/// Everything the engine can fail with. Each message says what went wrong and, where there is one,
/// which option or command would fix it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("Vulkan call {call} failed: {result}")]
    Vulkan {
        call: &'static str,
        result: ash::vk::Result,
    },
    #[error("could not load the Vulkan loader (install libvulkan1 and a driver such as mesa-vulkan-drivers): {0}")]
    Loader(String),
    #[error("no usable Vulkan device: {0}")]
    NoDevice(String),
    #[error("the device cannot do this: {0}")]
    Unsupported(String),
    #[error("GPU memory allocation failed: {0}")]
    Alloc(#[from] gpu_allocator::AllocationError),
    #[error(
        "{kind} {name} belongs to GPU context #{owner} and cannot be used on context #{context}; \
         share one Arc<Context> per process"
    )]
    ForeignResource {
        kind: &'static str,
        name: String,
        owner: u64,
        context: u64,
    },
    #[error("kernel {kernel}: {msg}")]
    Kernel { kernel: &'static str, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// Reading or writing a scene (glTF, GLB, OBJ, 3D Tiles) failed; the cause says which file and
    /// why, and its variant tells an unsafe URI from a malformed file or an I/O error.
    #[error("{0}")]
    Scene(#[from] stylecity_tiles::Error),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("no VGG-19 weights at {path}: run `stylecity weights fetch` (or pass your own with --weights FILE)")]
    WeightsMissing { path: PathBuf },
    #[error("could not fetch the VGG-19 weights: {0}")]
    Fetch(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Wraps an I/O error with the path it concerns, so the message names the file.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// A malformed or unsupported file.
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
}

/// Turns an `ash` result into ours, naming the Vulkan call that failed.
pub(crate) trait VkResultExt<T> {
    fn vk(self, call: &'static str) -> Result<T>;
}

impl<T> VkResultExt<T> for std::result::Result<T, ash::vk::Result> {
    fn vk(self, call: &'static str) -> Result<T> {
        self.map_err(|result| Error::Vulkan { call, result })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_errors_keep_their_variant() {
        let dir = tempfile::tempdir().unwrap();
        let broken = dir.path().join("broken.glb");
        std::fs::write(&broken, b"glTF\x02\0\0\0 not a GLB").unwrap();
        let open = |p| crate::scene::RenderScene::open(p).err().expect("refused");
        let e = open(&broken);
        assert!(
            matches!(e, Error::Scene(stylecity_tiles::Error::Malformed { .. })),
            "{e:?}"
        );
        let missing = dir.path().join("missing.gltf");
        let e = open(&missing);
        assert!(
            matches!(e, Error::Scene(stylecity_tiles::Error::Io { .. })),
            "{e:?}"
        );
    }
}
