//! The style patch bank on the real VGG-19: every crop's descriptor, taken from a window of one
//! pass over the whole image, picks that crop back out when the crop itself is the view; every
//! patch comes at the views' scale.

use stylecity::stylize::patches::{cut, nearest_patch, PatchBank, GRID};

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
    let bank = PatchBank::new(&gpu, &real_weights(), &style, None, 5, 11, 96).unwrap();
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
