//! The style patch bank on the real VGG-19: every crop's descriptor, taken from a window of one
//! pass over the whole image, picks that crop back out when the crop itself is the view; every
//! patch comes at the views' scale.

use stylecity::stylize::patches::{cut, nearest_patch, Crops, PatchBank, StyleBank, GRID};
use stylecity::vgg::net::Network;

use crate::common::{gpu, real_weights};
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
