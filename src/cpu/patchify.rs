//! Reference of `glsl/clip/patchify.comp`.

use crate::gpu::kernels::patchify::Push;

/// `patchify.comp` forward: `patches` (`[1 + grid², 3·p·p]`) gets row 0 zero (the class
/// token's) and, in row 1 + gy·grid + gx, the planar `image`'s patch (gy, gx) in the conv's
/// (channel, ky, kx) order.
pub fn patchify_fwd(image: &[f32], patches: &mut [f32], push: &Push) {
    let (size, p) = (push.size as usize, push.patch_size as usize);
    let (grid, cols) = (size / p, 3 * p * p);
    for (i, v) in patches[..(grid * grid + 1) * cols].iter_mut().enumerate() {
        let (t, c) = (i / cols, i % cols);
        *v = if t == 0 {
            0.0
        } else {
            let (gy, gx) = ((t - 1) / grid, (t - 1) % grid);
            let (ch, ky, kx) = (c / (p * p), (c / p) % p, c % p);
            image[(ch * size + gy * p + ky) * size + gx * p + kx]
        };
    }
}

/// `patchify.comp` with `BACKWARD`: each pixel of `d_image` takes the gradient of the one patch
/// value it fed.
pub fn patchify_bwd(d_patches: &[f32], d_image: &mut [f32], push: &Push) {
    let (size, p) = (push.size as usize, push.patch_size as usize);
    let (grid, cols) = (size / p, 3 * p * p);
    for (i, v) in d_image[..3 * size * size].iter_mut().enumerate() {
        let (ch, y, x) = (i / (size * size), (i / size) % size, i % size);
        let t = 1 + (y / p) * grid + x / p;
        *v = d_patches[t * cols + (ch * p + y % p) * p + x % p];
    }
}
