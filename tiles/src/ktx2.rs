//! KTX2 textures of `KHR_texture_basisu`: Basis Universal ETC1S (BasisLZ) and UASTC (raw or
//! Zstandard-supercompressed), decoded to RGBA8 and encoded back as KTX2 of the same kind.
//!
//! The codecs are Binomial's own, through the `basis-universal` crate, whose encoder writes and
//! whose transcoder reads only `.basis` files. Both containers carry the same payload (ETC1S
//! codebooks and Huffman tables, and per-slice bitstreams), so this module moves that payload
//! between them: a KTX2 file (parsed and bounds-checked by the `ktx2` crate and here) becomes a
//! one-image `.basis` file for the transcoder, and the encoder's `.basis` output becomes KTX2 laid
//! out as Basis Universal's own KTX2 writer lays it out.

use crate::error::{Error, Result};
use basis_universal::{
    BasisTextureFormat, ColorSpace, Compressor, CompressorParams, TranscodeParameters, Transcoder,
    TranscoderTextureFormat,
};
use ktx2::dfd::{self, Basic, ChannelTypeQualifiers, DataFormatFlags, SampleInformation};
use ktx2::{ColorModel, ColorPrimaries, SupercompressionScheme, TransferFunction};
use std::num::NonZeroU8;

/// The twelve bytes every KTX2 file starts with.
pub const MAGIC: &[u8; 12] = b"\xABKTX 20\xBB\r\n\x1A\n";

/// The widest or tallest texture read or written. Basis Universal's `.basis` slices store sizes
/// in 16 bits, and no GPU samples past 16384 texels a side.
pub const MAX_SIDE: u32 = 16384;

/// Zstandard level for supercompressed UASTC, Basis Universal's own default.
const ZSTD_LEVEL: i32 = 6;

/// Bytes of one UASTC block (4×4 texels).
const UASTC_BLOCK_BYTES: u64 = 16;

/// Which Basis Universal codec a KTX2 file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Codec {
    /// ETC1S with BasisLZ supercompression: small, lower quality.
    Etc1s,
    /// UASTC 4×4: larger, higher quality.
    Uastc,
}

/// What a KTX2 texture is made of, so that a replacement is written the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Kind {
    pub codec: Codec,
    /// UASTC levels are Zstandard-compressed (never set for ETC1S, which BasisLZ compresses).
    pub zstd: bool,
    /// The transfer function is sRGB (colour textures) rather than linear.
    pub srgb: bool,
    /// The file has a mip chain; a replacement gets a full one, generated from level 0.
    pub mipmaps: bool,
}

fn malformed(what: &str, msg: impl std::fmt::Display) -> Error {
    Error::malformed(what, format!("KTX2: {msg}"))
}

/// A KTX2 file that parsed and passed this module's checks, with its kind.
struct Parsed<'a> {
    reader: ktx2::Reader<&'a [u8]>,
    kind: Kind,
    alpha: bool,
    width: u32,
    height: u32,
}

fn parse<'a>(bytes: &'a [u8], what: &str) -> Result<Parsed<'a>> {
    let reader = ktx2::Reader::new(bytes).map_err(|e| malformed(what, e))?;
    let h = reader.header();
    let unsupported = |feature: String| {
        Error::unsupported(
            what,
            feature,
            "KTX2 textures are read when they are 2D Basis Universal (ETC1S or UASTC) images",
        )
    };
    if let Some(f) = h.format {
        return Err(unsupported(format!(
            "a KTX2 texture with vkFormat {} (not Basis Universal)",
            f.value()
        )));
    }
    if h.pixel_depth > 1 || h.layer_count > 1 || h.face_count != 1 {
        return Err(unsupported(format!(
            "a KTX2 array, cube map or volume ({} layers, {} faces, depth {})",
            h.layer_count, h.face_count, h.pixel_depth
        )));
    }
    let (width, height) = (h.pixel_width, h.pixel_height);
    if width > MAX_SIDE || height == 0 || height > MAX_SIDE {
        return Err(malformed(
            what,
            format!("{width}×{height} texels is not a 2D size up to {MAX_SIDE} a side"),
        ));
    }
    let full_chain = 32 - width.max(height).leading_zeros();
    if h.level_count > full_chain {
        return Err(malformed(
            what,
            format!(
                "{} mip levels is more than the {full_chain} a {width}×{height} texture has",
                h.level_count
            ),
        ));
    }
    let basic = reader
        .basic_dfd()
        .ok_or_else(|| malformed(what, "no basic data format descriptor"))?;
    let samples = &basic.sample_information;
    let (codec, zstd, alpha) = match (basic.color_model, h.supercompression_scheme) {
        (Some(ColorModel::ETC1S), Some(SupercompressionScheme::BasisLZ)) => {
            (Codec::Etc1s, false, samples.len() == 2)
        }
        (Some(ColorModel::UASTC), s @ (None | Some(SupercompressionScheme::Zstandard))) => {
            // khr_df.h's UASTC channel ids: 0 RGB, 3 RGBA, 4 RRR, 5 RRRG, 6 RG.
            let rgba = matches!(samples.first().map(|s| s.channel_type), Some(3 | 5));
            (Codec::Uastc, s.is_some(), rgba)
        }
        (model, scheme) => {
            return Err(unsupported(format!(
                "a KTX2 texture of colour model {:?} with supercompression {:?}",
                model.map(|m| m.value()),
                scheme.map(|s| s.value())
            )))
        }
    };
    let kind = Kind {
        codec,
        zstd,
        srgb: basic.transfer_function == Some(TransferFunction::SRGB),
        mipmaps: h.level_count > 1,
    };
    Ok(Parsed {
        reader,
        kind,
        alpha,
        width,
        height,
    })
}

/// The kind of a KTX2 file, from its header and descriptor alone.
pub fn kind(bytes: &[u8], what: &str) -> Result<Kind> {
    parse(bytes, what).map(|p| p.kind)
}

/// Width and height, from the header.
pub fn dimensions(bytes: &[u8], what: &str) -> Result<(u32, u32)> {
    parse(bytes, what).map(|p| (p.width, p.height))
}

/// Little-endian field writer for the `.basis` header and slice descriptors.
fn put(out: &mut Vec<u8>, value: u64, bytes: usize) {
    out.extend_from_slice(&value.to_le_bytes()[..bytes]);
}

/// `basis_file_header` (77 bytes) and `basis_slice_desc` (23 bytes) of basisu_file_headers.h.
const BASIS_HEADER_BYTES: usize = 77;
const BASIS_SLICE_BYTES: usize = 23;
const BASIS_VERSION: u64 = 0x13;
const BASIS_FLAG_ETC1S: u64 = 1;
const BASIS_FLAG_HAS_ALPHA_SLICES: u64 = 4;
const BASIS_SLICE_HAS_ALPHA: u64 = 1;

/// The ETC1S codebooks and Huffman tables, whichever container they came from.
struct Etc1sGlobal<'a> {
    endpoint_count: u64,
    endpoints: &'a [u8],
    selector_count: u64,
    selectors: &'a [u8],
    tables: &'a [u8],
}

/// A one-image, one-level `.basis` file holding `slices` (colour, then alpha for ETC1S).
fn basis_file(
    codec: Codec,
    width: u32,
    height: u32,
    global: Option<&Etc1sGlobal>,
    slices: &[(&[u8], bool)],
) -> Vec<u8> {
    let g = global.map_or((0, &[][..], 0, &[][..], &[][..]), |g| {
        (
            g.endpoint_count,
            g.endpoints,
            g.selector_count,
            g.selectors,
            g.tables,
        )
    });
    let has_alpha = slices.iter().any(|s| s.1);
    let descs = BASIS_HEADER_BYTES + BASIS_SLICE_BYTES * slices.len();
    let endpoints_at = descs;
    let selectors_at = endpoints_at + g.1.len();
    let tables_at = selectors_at + g.3.len();
    let mut slice_at = tables_at + g.4.len();
    let total = slice_at + slices.iter().map(|s| s.0.len()).sum::<usize>();
    let mut out = Vec::with_capacity(total);
    put(&mut out, u64::from(u16::from_le_bytes(*b"sB")), 2);
    put(&mut out, BASIS_VERSION, 2);
    put(&mut out, BASIS_HEADER_BYTES as u64, 2);
    // The transcoder checks CRCs only when asked to (`validate_file_checksums`).
    put(&mut out, 0, 2);
    put(&mut out, (total - BASIS_HEADER_BYTES) as u64, 4);
    put(&mut out, 0, 2);
    put(&mut out, slices.len() as u64, 3);
    put(&mut out, 1, 3);
    put(&mut out, matches!(codec, Codec::Uastc) as u64, 1);
    let flags = match codec {
        Codec::Etc1s => BASIS_FLAG_ETC1S,
        Codec::Uastc => 0,
    } | if has_alpha {
        BASIS_FLAG_HAS_ALPHA_SLICES
    } else {
        0
    };
    put(&mut out, flags, 2);
    put(&mut out, 0, 1); // cBASISTexType2D
    put(&mut out, 0, 3);
    put(&mut out, 0, 4);
    put(&mut out, 0, 8);
    put(&mut out, g.0, 2);
    put(&mut out, endpoints_at as u64, 4);
    put(&mut out, g.1.len() as u64, 3);
    put(&mut out, g.2, 2);
    put(&mut out, selectors_at as u64, 4);
    put(&mut out, g.3.len() as u64, 3);
    put(&mut out, tables_at as u64, 4);
    put(&mut out, g.4.len() as u64, 4);
    put(&mut out, BASIS_HEADER_BYTES as u64, 4);
    put(&mut out, 0, 8);
    debug_assert_eq!(out.len(), BASIS_HEADER_BYTES);
    for (data, alpha) in slices {
        put(&mut out, 0, 3);
        put(&mut out, 0, 1);
        put(&mut out, if *alpha { BASIS_SLICE_HAS_ALPHA } else { 0 }, 1);
        put(&mut out, u64::from(width), 2);
        put(&mut out, u64::from(height), 2);
        put(&mut out, u64::from(width.div_ceil(4)), 2);
        put(&mut out, u64::from(height.div_ceil(4)), 2);
        put(&mut out, slice_at as u64, 4);
        put(&mut out, data.len() as u64, 4);
        put(&mut out, 0, 2);
        slice_at += data.len();
    }
    for part in [g.1, g.3, g.4] {
        out.extend_from_slice(part);
    }
    for (data, _) in slices {
        out.extend_from_slice(data);
    }
    out
}

/// Reads a little-endian integer of `n` bytes at `at`, or `None` past the end.
fn le(bytes: &[u8], at: usize, n: usize) -> Option<u64> {
    let b = bytes.get(at..at.checked_add(n)?)?;
    Some(b.iter().rev().fold(0, |v, &x| (v << 8) | u64::from(x)))
}

/// `bytes[off..off + len]`, or an error naming `part`.
fn range<'a>(bytes: &'a [u8], off: u64, len: u64, part: &str, what: &str) -> Result<&'a [u8]> {
    off.checked_add(len)
        .and_then(|end| bytes.get(usize::try_from(off).ok()?..usize::try_from(end).ok()?))
        .ok_or_else(|| {
            malformed(
                what,
                format!(
                    "{part} (bytes {off}+{len}) runs past its section of {} bytes",
                    bytes.len()
                ),
            )
        })
}

/// Decodes level 0 to RGBA8.
pub fn decode(bytes: &[u8], what: &str) -> Result<image::RgbaImage> {
    let p = parse(bytes, what)?;
    let level = p
        .reader
        .levels()
        .next()
        .ok_or_else(|| malformed(what, "no mip levels"))?;
    let (w, h) = (p.width, p.height);
    let blocks = u64::from(w.div_ceil(4)) * u64::from(h.div_ceil(4));
    let basis = match p.kind.codec {
        Codec::Uastc => {
            let expected = blocks * UASTC_BLOCK_BYTES;
            let data = if p.kind.zstd {
                if level.uncompressed_byte_length != expected {
                    return Err(malformed(
                        what,
                        format!(
                            "level 0 declares {} uncompressed bytes; {w}×{h} UASTC is {expected}",
                            level.uncompressed_byte_length
                        ),
                    ));
                }
                // The capacity bounds what a lying stream can make us allocate.
                zstd::bulk::decompress(level.data, expected as usize)
                    .map_err(|e| malformed(what, format!("level 0 Zstandard stream: {e}")))?
            } else {
                level.data.to_vec()
            };
            if data.len() as u64 != expected {
                return Err(malformed(
                    what,
                    format!(
                        "level 0 has {} bytes; {w}×{h} UASTC is {expected}",
                        data.len()
                    ),
                ));
            }
            basis_file(Codec::Uastc, w, h, None, &[(&data, p.alpha)])
        }
        Codec::Etc1s => {
            let sgd = p.reader.supercompression_global_data();
            let field = |at: usize, n: usize| {
                le(sgd, at, n).ok_or_else(|| malformed(what, "BasisLZ global data is truncated"))
            };
            let endpoint_count = field(0, 2)?;
            let selector_count = field(2, 2)?;
            let endpoints_len = field(4, 4)?;
            let selectors_len = field(8, 4)?;
            let tables_len = field(12, 4)?;
            let images = u64::from(p.reader.header().level_count.max(1));
            let descs_end = 20 + 20 * images;
            let endpoints = range(sgd, descs_end, endpoints_len, "ETC1S endpoints", what)?;
            let selectors = range(
                sgd,
                descs_end + endpoints_len,
                selectors_len,
                "ETC1S selectors",
                what,
            )?;
            let tables = range(
                sgd,
                descs_end + endpoints_len + selectors_len,
                tables_len,
                "ETC1S Huffman tables",
                what,
            )?;
            // Image 0's descriptor: flags, then RGB and alpha slice offsets and lengths.
            let rgb = range(
                level.data,
                field(24, 4)?,
                field(28, 4)?,
                "the level 0 colour slice",
                what,
            )?;
            let alpha = range(
                level.data,
                field(32, 4)?,
                field(36, 4)?,
                "the level 0 alpha slice",
                what,
            )?;
            if endpoints.len() >= 1 << 24 || selectors.len() >= 1 << 24 {
                return Err(malformed(what, "ETC1S codebooks of 16 MiB or more"));
            }
            let global = Etc1sGlobal {
                endpoint_count,
                endpoints,
                selector_count,
                selectors,
                tables,
            };
            let mut slices = vec![(rgb, false)];
            if !alpha.is_empty() {
                slices.push((alpha, true));
            }
            basis_file(Codec::Etc1s, w, h, Some(&global), &slices)
        }
    };
    transcode(&basis, w, h, what)
}

fn transcode(basis: &[u8], w: u32, h: u32, what: &str) -> Result<image::RgbaImage> {
    let failed = |msg: String| Error::Image {
        what: what.to_string(),
        source: image::ImageError::Decoding(image::error::DecodingError::new(
            image::error::ImageFormatHint::Name("KTX2".into()),
            msg,
        )),
    };
    let mut t = Transcoder::new();
    t.prepare_transcoding(basis)
        .map_err(|()| failed("Basis Universal rejected the ETC1S codebooks or tables".into()))?;
    let rgba = t
        .transcode_image_level(
            basis,
            TranscoderTextureFormat::RGBA32,
            TranscodeParameters::default(),
        )
        .map_err(|e| {
            failed(format!(
                "Basis Universal could not transcode level 0: {e:?}"
            ))
        })?;
    image::RgbaImage::from_raw(w, h, rgba)
        .ok_or_else(|| failed("the transcoder returned the wrong number of texels".into()))
}

/// One slice of the encoder's `.basis` output.
struct BasisSlice<'a> {
    level: usize,
    alpha: bool,
    data: &'a [u8],
}

/// The encoder's `.basis` output, split into its global data and slices.
struct BasisOutput<'a> {
    global: Etc1sGlobal<'a>,
    slices: Vec<BasisSlice<'a>>,
}

fn split_basis<'a>(basis: &'a [u8], what: &str) -> Result<BasisOutput<'a>> {
    let bad = || {
        malformed(
            what,
            "the Basis Universal encoder wrote an unexpected .basis file",
        )
    };
    let f = |at: usize, n: usize| le(basis, at, n).ok_or_else(bad);
    let part = |off: u64, len: u64| range(basis, off, len, "a .basis section", what);
    let total_slices = f(14, 3)? as usize;
    let global = Etc1sGlobal {
        endpoint_count: f(39, 2)?,
        endpoints: part(f(41, 4)?, f(45, 3)?)?,
        selector_count: f(48, 2)?,
        selectors: part(f(50, 4)?, f(54, 3)?)?,
        tables: part(f(57, 4)?, f(61, 4)?)?,
    };
    let descs = f(65, 4)? as usize;
    let mut slices = Vec::with_capacity(total_slices);
    for s in 0..total_slices {
        let at = descs + s * BASIS_SLICE_BYTES;
        if f(at, 3)? != 0 {
            return Err(bad());
        }
        slices.push(BasisSlice {
            level: f(at + 3, 1)? as usize,
            alpha: f(at + 4, 1)? & BASIS_SLICE_HAS_ALPHA != 0,
            data: part(f(at + 13, 4)?, f(at + 17, 4)?)?,
        });
    }
    Ok(BasisOutput { global, slices })
}

/// The data format descriptor Basis Universal's KTX2 writer gives each kind.
fn dfd(codec: Codec, srgb: bool, alpha: bool, supercompressed: bool) -> Vec<u8> {
    let nz = |v: u8| NonZeroU8::new(v).expect("non-zero constant");
    let sample = |bit_offset: u16, bits: u8, channel_type: u8| SampleInformation {
        bit_offset,
        bit_length: nz(bits),
        channel_type,
        channel_type_qualifiers: ChannelTypeQualifiers::empty(),
        sample_positions: [0; 4],
        lower: 0,
        upper: u32::MAX,
    };
    let (model, block_bytes, samples) = match codec {
        // ETC1S: an RGB slice and, with alpha, an AAA slice (channel id 15).
        Codec::Etc1s => (
            ColorModel::ETC1S,
            8,
            if alpha {
                vec![sample(0, 64, 0), sample(64, 64, 15)]
            } else {
                vec![sample(0, 64, 0)]
            },
        ),
        // UASTC: one 128-bit sample, RGBA (3) or RGB (0).
        Codec::Uastc => (
            ColorModel::UASTC,
            16,
            vec![sample(0, 128, if alpha { 3 } else { 0 })],
        ),
    };
    let mut bytes_planes = [0; 8];
    if !supercompressed {
        bytes_planes[0] = block_bytes;
    }
    let block = dfd::Block::Basic(Basic {
        color_model: Some(model),
        color_primaries: Some(ColorPrimaries::BT709),
        transfer_function: Some(if srgb {
            TransferFunction::SRGB
        } else {
            TransferFunction::Linear
        }),
        flags: DataFormatFlags::empty(),
        texel_block_dimensions: [nz(4), nz(4), nz(1), nz(1)],
        bytes_planes,
        sample_information: samples,
    })
    .to_vec();
    let mut out = ((block.len() + 4) as u32).to_le_bytes().to_vec();
    out.extend_from_slice(&block);
    out
}

/// Encodes `img` as a KTX2 file of `kind`.
pub fn encode(img: &image::RgbaImage, kind: Kind, what: &str) -> Result<Vec<u8>> {
    let failed = |msg: String| Error::Image {
        what: what.to_string(),
        source: image::ImageError::Encoding(image::error::EncodingError::new(
            image::error::ImageFormatHint::Name("KTX2".into()),
            msg,
        )),
    };
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(failed(format!(
            "{w}×{h} texels is not a size KTX2 is written at (1 to {MAX_SIDE} a side)"
        )));
    }
    let mut params = CompressorParams::new();
    params.set_print_status_to_stdout(false);
    params.set_basis_format(match kind.codec {
        Codec::Etc1s => BasisTextureFormat::ETC1S,
        Codec::Uastc => BasisTextureFormat::UASTC4x4,
    });
    params.set_etc1s_quality_level(basis_universal::ETC1S_QUALITY_DEFAULT);
    params.set_uastc_quality_level(basis_universal::UASTC_QUALITY_DEFAULT);
    let space = if kind.srgb {
        ColorSpace::Srgb
    } else {
        ColorSpace::Linear
    };
    // Both, as basisu's `-linear` does: error metrics, and whether mips filter in linear light.
    params.set_color_space(space);
    params.set_mip_color_space(space);
    params.set_generate_mipmaps(kind.mipmaps);
    params.source_image_mut(0).init(img.as_raw(), w, h, 4);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get() as u32);
    let mut compressor = Compressor::new(threads);
    // SAFETY: the parameters hold one valid RGBA8 image of w×h, both sides at most MAX_SIDE,
    // and a format and quality levels from the crate's own constants.
    unsafe {
        if !compressor.init(&params) {
            return Err(failed("Basis Universal refused its parameters".into()));
        }
        compressor
            .process()
            .map_err(|e| failed(format!("Basis Universal failed: {e:?}")))?;
    }
    let basis = compressor.basis_file();
    let out = split_basis(basis, what)?;
    let alpha = out.slices.iter().any(|s| s.alpha);
    let levels = out.slices.iter().map(|s| s.level + 1).max().unwrap_or(0);
    if levels == 0 {
        return Err(failed("Basis Universal wrote no slices".into()));
    }
    // Level data (colour slice, then alpha) and, for ETC1S, each slice's place in its level.
    let mut level_data: Vec<Vec<u8>> = vec![Vec::new(); levels];
    let mut image_descs = vec![[0u32; 5]; levels];
    for s in &out.slices {
        let data = &mut level_data[s.level];
        let at = data.len() as u32;
        let slot = if s.alpha { 3 } else { 1 };
        image_descs[s.level][slot] = at;
        image_descs[s.level][slot + 1] = s.data.len() as u32;
        data.extend_from_slice(s.data);
    }
    let supercompressed = kind.codec == Codec::Etc1s || kind.zstd;
    let mut sgd = Vec::new();
    if kind.codec == Codec::Etc1s {
        let g = &out.global;
        put(&mut sgd, g.endpoint_count, 2);
        put(&mut sgd, g.selector_count, 2);
        put(&mut sgd, g.endpoints.len() as u64, 4);
        put(&mut sgd, g.selectors.len() as u64, 4);
        put(&mut sgd, g.tables.len() as u64, 4);
        put(&mut sgd, 0, 4);
        for d in &image_descs {
            for v in d {
                put(&mut sgd, u64::from(*v), 4);
            }
        }
        for part in [g.endpoints, g.selectors, g.tables] {
            sgd.extend_from_slice(part);
        }
    }
    let stored: Vec<Vec<u8>> = if kind.codec == Codec::Uastc && kind.zstd {
        level_data
            .iter()
            .map(|d| {
                zstd::bulk::compress(d, ZSTD_LEVEL).map_err(|e| failed(format!("Zstandard: {e}")))
            })
            .collect::<Result<_>>()?
    } else {
        level_data.clone()
    };

    let dfd = dfd(kind.codec, kind.srgb, alpha, supercompressed);
    let mut kvd = Vec::new();
    let writer = format!("stylecity {}", env!("CARGO_PKG_VERSION"));
    let entry_len = "KTXwriter".len() + 1 + writer.len() + 1;
    put(&mut kvd, entry_len as u64, 4);
    kvd.extend_from_slice(b"KTXwriter\0");
    kvd.extend_from_slice(writer.as_bytes());
    kvd.push(0);
    kvd.resize(kvd.len().next_multiple_of(4), 0);

    let index_end = ktx2::Header::LENGTH + levels * ktx2::LevelIndex::LENGTH;
    let mut file = vec![0u8; index_end];
    let dfd_at = file.len();
    file.extend_from_slice(&dfd);
    let kvd_at = file.len();
    file.extend_from_slice(&kvd);
    let sgd_at = if sgd.is_empty() {
        0
    } else {
        file.resize(file.len().next_multiple_of(8), 0);
        let at = file.len();
        file.extend_from_slice(&sgd);
        at
    };
    // Smallest level first, as the KTX2 specification recommends for streaming; unsupercompressed
    // levels start on 16-byte boundaries (the UASTC block size).
    let mut index = vec![
        ktx2::LevelIndex {
            byte_offset: 0,
            byte_length: 0,
            uncompressed_byte_length: 0,
        };
        levels
    ];
    for l in (0..levels).rev() {
        if !supercompressed {
            file.resize(file.len().next_multiple_of(16), 0);
        }
        index[l] = ktx2::LevelIndex {
            byte_offset: file.len() as u64,
            byte_length: stored[l].len() as u64,
            uncompressed_byte_length: match kind.codec {
                Codec::Uastc => level_data[l].len() as u64,
                Codec::Etc1s => 0,
            },
        };
        file.extend_from_slice(&stored[l]);
    }
    let header = ktx2::Header {
        format: None,
        type_size: 1,
        pixel_width: w,
        pixel_height: h,
        pixel_depth: 0,
        layer_count: 0,
        face_count: 1,
        level_count: levels as u32,
        supercompression_scheme: match kind.codec {
            Codec::Etc1s => Some(SupercompressionScheme::BasisLZ),
            Codec::Uastc if kind.zstd => Some(SupercompressionScheme::Zstandard),
            Codec::Uastc => None,
        },
        index: ktx2::Index {
            dfd_byte_offset: dfd_at as u32,
            dfd_byte_length: dfd.len() as u32,
            kvd_byte_offset: kvd_at as u32,
            kvd_byte_length: kvd.len() as u32,
            sgd_byte_offset: sgd_at as u64,
            sgd_byte_length: sgd.len() as u64,
        },
    };
    file[..ktx2::Header::LENGTH].copy_from_slice(&header.as_bytes());
    for (l, entry) in index.iter().enumerate() {
        let at = ktx2::Header::LENGTH + l * ktx2::LevelIndex::LENGTH;
        file[at..at + ktx2::LevelIndex::LENGTH].copy_from_slice(&entry.as_bytes());
    }
    Ok(file)
}
