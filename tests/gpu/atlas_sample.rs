use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stylecity::atlas::cache::plan;
use stylecity::atlas::{Atlas, AtlasCache, AtlasWriter, TexelFormat, WriterOptions};
use stylecity::cpu::atlas_sample::{atlas_sample, full_residency};

use crate::common::{assert_close, gpu, Tol};

#[test]
fn atlas_sample_matches_cpu() {
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let (w, h, tile) = (300u32, 257u32, 32u32);
    for (i, format) in [TexelFormat::Rgba8, TexelFormat::Rgb8, TexelFormat::Rgba16f]
        .into_iter()
        .enumerate()
    {
        let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
        let colors: Vec<[f32; 4]> = (0..w * h)
            .map(|_| std::array::from_fn(|_| rng.gen_range(0.0..1.0)))
            .collect();
        let mut data = Vec::new();
        format.encode(&colors, &mut data);
        let path = dir.path().join(format!("{}.atlas", format.name()));
        let options = WriterOptions {
            tile,
            ..WriterOptions::default()
        };
        let mut writer = AtlasWriter::create(&path, format, w, h, options).unwrap();
        writer.push_rows(&data).unwrap();
        writer.finish().unwrap();

        let atlas = Atlas::open(&path).unwrap();
        let (table, texels) = full_residency(&atlas).unwrap();
        // About a dozen slots for 90+ tiles: the batch runs in several groups with evictions.
        let budget = 64 << 10;
        let mut cache = AtlasCache::new(&ctx, Atlas::open(&path).unwrap(), budget).unwrap();
        for (level, n) in [(0u32, 4099usize), (1, 257), (0, 7)] {
            let uvs: Vec<[f32; 2]> = (0..n).map(|_| [rng.gen(), rng.gen()]).collect();
            let buffer = cache.sample(level, &uvs).unwrap();
            let got: Vec<f32> = ctx.readback(&buffer, 0, n * 4).unwrap();
            let (points, push) = plan(&atlas, level, &uvs).unwrap();
            let mut want = vec![[0.0f32; 4]; n];
            atlas_sample(
                &table,
                &texels,
                &points,
                &mut want,
                &push,
                format == TexelFormat::Rgba16f,
            );
            assert_close(
                &format!("atlas_sample {} level {level}", format.name()),
                &got,
                bytemuck::cast_slice(&want),
                Tol {
                    abs: 1e-5,
                    rel: 1e-5,
                },
            );
        }
        let stats = cache.stats();
        assert!(stats.used_bytes <= budget, "{stats:?}");
        assert!(
            stats.slots < 90 && stats.misses > stats.slots as u64,
            "{stats:?}"
        );
        // A batch that fits is resident after its first use: the second pass only hits.
        let uvs: Vec<[f32; 2]> = (0..5).map(|_| [rng.gen(), rng.gen()]).collect();
        cache.sample(0, &uvs).unwrap();
        let before = cache.stats();
        cache.sample(0, &uvs).unwrap();
        let after = cache.stats();
        assert_eq!(after.misses, before.misses, "{after:?}");
        assert!(after.hits > before.hits, "{after:?}");
    }
}

#[test]
fn atlas_cache_refuses_a_budget_below_one_tile() {
    let ctx = gpu();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("small.atlas");
    let mut writer =
        AtlasWriter::create(&path, TexelFormat::Rgba8, 20, 20, WriterOptions::default()).unwrap();
    writer.push_rows(&vec![7u8; 20 * 20 * 4]).unwrap();
    writer.finish().unwrap();
    let err = AtlasCache::new(&ctx, Atlas::open(&path).unwrap(), 4096)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("at least") && err.contains("--memory-budget"),
        "{err}"
    );
}
