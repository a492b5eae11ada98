//! The out-of-core atlas store: a texture as a memory-mapped pyramid of fixed-size tiles, so that
//! gigapixel atlases are ingested, sampled, baked and exported without ever being whole in RAM or
//! on the GPU.
//!
//! # File format, version 1 (all integers little-endian)
//!
//! ```text
//! offset  size  field
//!      0     8  magic "SCATLAS\x1a"
//!      8     4  version (1)
//!     12     4  texel format: 0 RGBA8, 1 RGB8, 2 RGBA16F (four IEEE half floats)
//!     16     4  width of level 0        20  4  height of level 0
//!     24     4  tile payload side T (a power of two, 16..=4096)
//!     28     4  border B (1..=T/4)
//!     32     4  level count             36  4  reserved (0)
//!     40     8  data offset (4096)      48  8  tile stride S (bytes, a multiple of 4096)
//!     56     8  tile count              64  8  file length
//!     72    48  zero
//!    120     8  FNV-1a 64 of bytes 0..120
//!   4096        tiles
//! ```
//!
//! - Level k+1 halves level k, rounding up (`ceil(w/2)` × `ceil(h/2)`), down to 1×1. Each of its
//!   texels is the rounded mean of the 2×2 block of level k at (2x, 2y), the column or row past an
//!   odd edge repeating the last one.
//! - Each level is split into `ceil(w/T)` × `ceil(h/T)` tiles, stored level after level, row-major.
//!   Tile i lives at `4096 + i·S`.
//! - A stored tile is `P = T + 2B` texels square, row-major: stored texel (px, py) of tile
//!   (tx, ty) is image texel `(clamp(tx·T + px − B, 0, w−1), clamp(ty·T + py − B, 0, h−1))`.
//!   The border duplicates the neighbours (and clamps at the image edge), so a bilinear tap
//!   around any texel of the payload reads one tile only, and a tile's pages hold nothing else.
//! - Every field the header states but could be derived (levels, stride, tile count, length) is
//!   recomputed on open and must agree; the file must be at least as long as stated.
//!
//! Stores are written to `NAME.tmp` and renamed when complete, and are never modified in place.

pub mod cache;
pub mod export;
pub mod format;
pub mod ingest;
pub mod store;
pub mod writer;

pub use cache::{AtlasCache, CacheStats};
pub use export::{export, ExportReport};
pub use format::{Header, Layout, Level, TexelFormat};
pub use ingest::{ingest, IngestOptions, IngestReport};
pub use store::Atlas;
pub use writer::{AtlasWriter, WriterOptions};
