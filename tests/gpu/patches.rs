//! The style patch bank on the real VGG-19: every crop's descriptor, taken from a window of one
//! pass over the whole image, picks that crop back out when the crop itself is the view; every
//! patch comes at the views' scale.

use stylecity::loss::{LossConfig, PerceptualLoss};
use stylecity::stylize::patches::{
    cut, nearest_patch, Crops, PatchBank, StoredTargets, StyleBank, TargetsKey, GRID,
};
use stylecity::vgg::net::Network;

use crate::common::{gpu, random_weights, real_weights};
use crate::stylize::style_path;

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn patch_bank_picks_the_crop_a_view_shows() {
    let gpu = gpu();
    let style = image::open(style_path()).unwrap().to_rgb8();
    let random = Crops::Random { count: 5, seed: 11 };
    let bank = PatchBank::new(&gpu, &real_weights(), &style, None, random, 96).unwrap();
    assert_eq!(bank.patches.len(), 6);
    assert_eq!(bank.descriptors.len(), 6);
    for (k, c) in bank.crops.iter().enumerate() {
        let d = &bank.descriptors[k];
        assert_eq!(d.len(), GRID.pow(4));
        assert!(d
            .iter()
            .all(|v| v.is_finite() && (-1e-4..=1.0 + 1e-4).contains(v)));
        let p = &bank.patches[k];
        // Resized to the views' long side, the crop's shape kept.
        assert_eq!(p.rgb.width.max(p.rgb.height), 96, "crop {k}: {c:?}");
        let aspect = |w: u32, h: u32| w as f64 / h as f64;
        let (want, got) = (aspect(c.width, c.height), aspect(p.rgb.width, p.rgb.height));
        assert!((got / want - 1.0).abs() < 0.05, "crop {k}: {c:?}");
        // The crop run through VGG on its own differs from its window of the whole image
        // only near its borders (zero padding), so it is still nearest its own descriptor.
        let view = bank.descriptor(&cut(&style, None, *c).rgb).unwrap();
        assert_eq!(nearest_patch(&view, &bank), k, "crop {k}: {c:?}");
    }
}

/// A render-farm job's bank, made once, saved and loaded by every shard: the same patches and
/// descriptors as a bank each shard would make itself, and refused for another style.
#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn a_stored_bank_is_the_bank_recomputed() {
    let gpu = gpu();
    let weights = real_weights();
    // A small style image: the bank's passes are what is compared, not the image.
    let full = image::open(style_path()).unwrap().to_rgb8();
    let style = image::imageops::resize(&full, 160, 120, image::imageops::FilterType::Triangle);
    let labels = image::GrayImage::from_fn(style.width(), style.height(), |x, _| {
        image::Luma([(x % 3) as u8])
    });
    let made = StyleBank::describe(&Network::new(&gpu, &weights).unwrap(), &style, 3, 7).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("style_bank.json");
    made.save(&path).unwrap();
    let loaded = StyleBank::load(&path).unwrap();
    assert_eq!(loaded, made, "JSON keeps every float");
    let stored = PatchBank::new(
        &gpu,
        &weights,
        &style,
        Some(&labels),
        Crops::Stored(&loaded),
        64,
    )
    .unwrap();
    let random = Crops::Random { count: 3, seed: 7 };
    let again = PatchBank::new(&gpu, &weights, &style, Some(&labels), random, 64).unwrap();
    assert_eq!(stored.crops, again.crops);
    assert_eq!(stored.patches, again.patches);
    // One device, one pass of the same kernels: the descriptors agree to the last bit.
    assert_eq!(stored.descriptors, again.descriptors);

    let mut other = style.clone();
    other.put_pixel(0, 0, image::Rgb([0, 0, 0]));
    let refused = PatchBank::new(&gpu, &weights, &other, None, Crops::Stored(&loaded), 64);
    let err = refused
        .err()
        .expect("another style image is refused")
        .to_string();
    assert!(err.contains("another style image"), "{err}");
    let mut old = serde_json::to_value(&made).unwrap();
    old["version"] = 0.into();
    std::fs::write(&path, old.to_string()).unwrap();
    let err = StyleBank::load(&path).unwrap_err().to_string();
    assert!(err.contains("plan the job again"), "{err}");
}

/// A render-farm job's style statistics, computed once by its plan, saved and loaded by every
/// shard: the loaded targets are the computed ones to the last bit, uploading them runs no
/// VGG-19 pass (the loss counts its passes), and a recomputation on the same device gives the
/// same bits again (the moments are reduced in a fixed order).
#[test]
fn stored_style_targets_are_the_computed_ones_without_a_pass() {
    let gpu = gpu();
    let weights = random_weights(4400);
    let style = image::RgbImage::from_fn(300, 200, |x, y| {
        image::Rgb([(x % 251) as u8, (y * 3 % 256) as u8, ((x + y) % 97) as u8])
    });
    // Sky above, buildings, road below: classes the statistics carry.
    let labels = image::GrayImage::from_fn(300, 200, |_, y| {
        image::Luma([[0, 1, 3][y as usize * 3 / 200]])
    });
    let random = Crops::Random { count: 2, seed: 5 };
    let bank = PatchBank::new(&gpu, &weights, &style, Some(&labels), random, 64).unwrap();
    let loss = || PerceptualLoss::new(&gpu, &weights, 64, 64, LossConfig::default()).unwrap();
    let mut planned = loss();
    let computed = bank.style_targets(&mut planned, None).unwrap();
    assert_eq!(planned.style_passes(), 3, "one pass per patch");
    assert!(computed.iter().all(|t| !t.classes.is_empty()));

    let described =
        StyleBank::describe(&Network::new(&gpu, &weights).unwrap(), &style, 2, 5).unwrap();
    let key = TargetsKey::of(&style, Some(&labels), &described, 64, &weights);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("style_targets.json");
    StoredTargets::new(key.clone(), &computed)
        .save(&path)
        .unwrap();
    let loaded = StoredTargets::load(&path).unwrap();
    loaded.check(&key).unwrap();

    let mut shard = loss();
    let uploaded = bank.style_targets(&mut shard, Some(&loaded)).unwrap();
    assert_eq!(
        shard.style_passes(),
        0,
        "a shard runs no VGG-19 pass over the patches"
    );
    let stats =
        |t: &[stylecity::loss::StyleTargets]| t.iter().map(|t| t.stats()).collect::<Vec<_>>();
    assert_eq!(stats(&uploaded), stats(&computed), "bit for bit");
    let again = bank.style_targets(&mut shard, None).unwrap();
    assert_eq!(shard.style_passes(), 3);
    assert_eq!(stats(&again), stats(&computed), "recomputed, bit for bit");

    // Statistics of another loss (no colour term: no input tap) are refused, naming the file.
    let mut plain = PerceptualLoss::new(
        &gpu,
        &weights,
        64,
        64,
        LossConfig {
            colour_weight: 0.0,
            ..LossConfig::default()
        },
    )
    .unwrap();
    let err = bank
        .style_targets(&mut plain, Some(&loaded))
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("style_targets.json") && err.contains("plan the job again"),
        "{err}"
    );
    // And another weights' statistics are stale.
    let other = TargetsKey::of(&style, Some(&labels), &described, 64, &random_weights(4401));
    let err = loaded.check(&other).unwrap_err().to_string();
    assert!(err.contains("VGG-19 weights"), "{err}");
}
