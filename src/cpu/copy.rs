//! Reference of `glsl/util/copy.comp`.

/// `dst[i] = src[i]` for the first `n4` vec4s.
pub fn copy(src: &[[f32; 4]], dst: &mut [[f32; 4]], n4: usize) {
    dst[..n4].copy_from_slice(&src[..n4]);
}
