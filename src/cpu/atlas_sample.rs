//! Reference of `glsl/atlas/atlas_sample.comp`.

use half::f16;

use crate::atlas::cache::SamplePoint;
use crate::gpu::kernels::atlas_sample;

/// One texel of slot `base` (in texels) at (`x`, `y`), as `fetch` in the shader.
fn fetch(texels: &[u32], half: bool, pitch: u32, base: usize, x: i64, y: i64) -> [f32; 4] {
    let i = base + y as usize * pitch as usize + x as usize;
    if half {
        let h = |w: u32| {
            [
                f16::from_bits(w as u16).to_f32(),
                f16::from_bits((w >> 16) as u16).to_f32(),
            ]
        };
        let (a, b) = (h(texels[2 * i]), h(texels[2 * i + 1]));
        return [a[0], a[1], b[0], b[1]];
    }
    let w = texels[i];
    std::array::from_fn(|c| ((w >> (8 * c)) & 0xff) as f32 / 255.0)
}

fn mix(a: [f32; 4], b: [f32; 4], t: f32) -> [f32; 4] {
    std::array::from_fn(|c| a[c] * (1.0 - t) + b[c] * t)
}

/// `colors[dst]` = bilinear sample of the resident tile of each sample in `first..first+count`.
pub fn atlas_sample(
    page_table: &[u32],
    texels: &[u32],
    samples: &[SamplePoint],
    colors: &mut [[f32; 4]],
    pc: &atlas_sample::Push,
    half: bool,
) {
    for s in 0..pc.count as usize {
        let smp = samples[pc.first as usize + s];
        let slot_plus_one = page_table[smp.page as usize];
        if slot_plus_one == 0 {
            colors[smp.dst as usize] = [f32::NAN; 4];
            continue;
        }
        let local = smp.page - pc.first_page;
        let tx = (local % pc.tiles_x) as i64;
        let ty = (local / pc.tiles_x) as i64;
        let uv = smp.uv.map(|c| c.clamp(0.0, 1.0));
        let p = [
            uv[0] * pc.width as f32 - 0.5,
            uv[1] * pc.height as f32 - 0.5,
        ];
        let p0 = p.map(f32::floor);
        let f = [p[0] - p0[0], p[1] - p0[1]];
        let hi = pc.pitch as i64 - 2;
        let lx = (p0[0] as i64 - tx * pc.tile as i64 + pc.border as i64).clamp(0, hi);
        let ly = (p0[1] as i64 - ty * pc.tile as i64 + pc.border as i64).clamp(0, hi);
        let base = (slot_plus_one as usize - 1) * pc.pitch as usize * pc.pitch as usize;
        let c00 = fetch(texels, half, pc.pitch, base, lx, ly);
        let c10 = fetch(texels, half, pc.pitch, base, lx + 1, ly);
        let c01 = fetch(texels, half, pc.pitch, base, lx, ly + 1);
        let c11 = fetch(texels, half, pc.pitch, base, lx + 1, ly + 1);
        colors[smp.dst as usize] = mix(mix(c00, c10, f[0]), mix(c01, c11, f[0]), f[1]);
    }
}

/// The page table and slot texels of a fully resident store (tile p of the store in slot p),
/// which is how the reference samples without a cache.
pub fn full_residency(atlas: &crate::atlas::Atlas) -> crate::Result<(Vec<u32>, Vec<u32>)> {
    let (mut table, mut texels, mut words) = (Vec::new(), Vec::new(), Vec::new());
    for (k, l) in atlas.levels().iter().enumerate() {
        for ty in 0..l.tiles_y {
            for tx in 0..l.tiles_x {
                crate::atlas::cache::gpu_texels(atlas, k as u32, tx, ty, &mut words)?;
                texels.extend_from_slice(&words);
                table.push(table.len() as u32 + 1);
            }
        }
    }
    Ok((table, texels))
}
