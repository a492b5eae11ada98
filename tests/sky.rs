//! Sky synthesis on the bundled style photographs and against real HDRI panoramas (Greg Zaal,
//! HDRI Haven, CC0), and `stylecity sky` end to end.

use std::path::PathBuf;
use std::process::Command;

use glam::Vec3;
use stylecity::labels;
use stylecity::render::sampler::{linear_to_lab, linear_to_srgb};
use stylecity::sky::synth::{synthesize, SkyConfig, SkySource};
use stylecity::sky::Panorama;

fn data(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tools/data")
        .join(path)
}

fn small(seed: u64) -> SkyConfig {
    SkyConfig {
        width: 256,
        seed,
        ..SkyConfig::default()
    }
}

#[test]
fn bundled_styles_give_skies_of_their_colour_with_an_invisible_wrap() {
    for name in [
        "city_overcast",
        "field_night",
        "field_sunrise",
        "lagoon_sunset",
        "venice_sunset",
    ] {
        let style = image::open(data(&format!("styles/{name}.png")))
            .unwrap()
            .to_rgb8();
        let labels = labels::style::segment(&style);
        let (pano, report) = synthesize(&style, &labels, &small(3)).unwrap();
        assert_eq!(report.source, SkySource::Sky, "{name}");
        // ΔE*ab of about 2.3 is a just-noticeable difference.
        assert!(report.lab_distance < 3.0, "{name}: {report:?}");
        let (across, p95) = pano.wrap_steps();
        assert!(across <= p95, "{name}: wrap {across} vs neighbours {p95}");
        // The zenith has no pinch: its rows are nearly uniform.
        let top: Vec<f32> = (0..pano.width).map(|x| pano.rgb[x as usize][1]).collect();
        let (lo, hi) = top
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(
            hi - lo < 0.05 * hi.max(1e-3) + 0.01,
            "{name}: zenith {lo}..{hi}"
        );
    }
}

#[test]
fn the_sky_is_deterministic_for_a_seed() {
    let style = image::open(data("styles/lagoon_sunset.png"))
        .unwrap()
        .to_rgb8();
    let labels = labels::style::segment(&style);
    let (a, _) = synthesize(&style, &labels, &small(7)).unwrap();
    let (b, _) = synthesize(&style, &labels, &small(7)).unwrap();
    let (c, _) = synthesize(&style, &labels, &small(8)).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
}

/// A level pinhole photo of `pano` facing u = 0.5, with a 60° vertical field of view, exposed so
/// that the median sky pixel is mid-grey and clipped to 8 bits, as a style photo would be.
fn photo_of(pano: &Panorama, width: u32, height: u32) -> image::RgbImage {
    let focal = height as f32 * 0.5 / 30f32.to_radians().tan();
    let forward = Panorama::direction(0.5, 0.5);
    let right = forward.cross(Vec3::Z);
    let ray = |x: u32, y: u32| {
        let px = (x as f32 + 0.5 - width as f32 * 0.5) / focal;
        let py = (height as f32 * 0.5 - (y as f32 + 0.5)) / focal;
        (forward + right * px + Vec3::Z * py).normalize()
    };
    let mut lum: Vec<f32> = (0..width * height / 2)
        .map(|i| {
            let c = pano.lookup(ray(i % width, i / width));
            0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
        })
        .collect();
    lum.sort_by(f32::total_cmp);
    let exposure = 0.2 / lum[lum.len() / 2].max(1e-6);
    image::RgbImage::from_fn(width, height, |x, y| {
        let c = pano.lookup(ray(x, y));
        image::Rgb(c.map(|v| (linear_to_srgb(v * exposure) * 255.0).round() as u8))
    })
}

#[test]
fn skies_made_from_a_photo_of_a_real_panorama_match_its_sky_where_the_photo_saw_it() {
    // The photo sees elevations up to 30°; between 5° and 25° the synthesized sky's mean colour
    // per elevation must be close to the real panorama's (exposed the same way). Only the sunset
    // panorama is open sky down to 5° (a sea horizon) around u = 0.5: the others have buildings
    // and trees there, which a sky should not reproduce.
    for name in ["sunset"] {
        let real = Panorama::load(&data(&format!("hdri/{name}.exr"))).unwrap();
        let photo = photo_of(&real, 320, 240);
        let labels = image::GrayImage::from_fn(320, 240, |_, y| {
            // Above 5° is sky; label it so, to test the synthesis rather than the heuristic
            // segmenter.
            image::Luma([if y < 100 { 0 } else { 1 }])
        });
        let (sky, _) = synthesize(&photo, &labels, &small(1)).unwrap();
        let mut exposed = Vec::new();
        for elevation_deg in [5.0f32, 10.0, 15.0, 20.0, 25.0] {
            let v = 0.5 - elevation_deg / 180.0;
            let mean = |p: &Panorama| -> [f32; 3] {
                let mut acc = [0.0f32; 3];
                // Azimuths the photo saw: ±30° around u = 0.5.
                for k in 0..16 {
                    let u = 0.5 + (k as f32 / 15.0 - 0.5) / 6.0;
                    let c = p.lookup(Panorama::direction(u, v));
                    (0..3).for_each(|i| acc[i] += c[i] / 16.0);
                }
                acc
            };
            exposed.push((mean(&real), mean(&sky)));
        }
        // Match exposure on the mean luminance, then compare colour per elevation.
        let luma = |c: [f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
        let gain = exposed.iter().map(|e| luma(e.1)).sum::<f32>()
            / exposed.iter().map(|e| luma(e.0)).sum::<f32>();
        for (i, (r, s)) in exposed.iter().enumerate() {
            let (a, b) = (linear_to_lab(r.map(|v| v * gain)), linear_to_lab(*s));
            let de = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt();
            assert!(
                de < 5.0,
                "{name} at {}°: ΔE {de} ({a:?} vs {b:?})",
                5 + 5 * i
            );
        }
    }
}

#[test]
fn the_sky_command_writes_the_panorama_and_the_cube_faces() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sky");
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(["sky", "--size", "128", "--json", "--style"])
        .arg(data("styles/venice_sunset.png"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let figures: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(figures["sky_source"], "sky");
    assert_eq!(figures["height"], 64);
    let pano = Panorama::load(&out.join("sky.exr")).unwrap();
    assert_eq!((pano.width, pano.height), (128, 64));
    for face in ["px", "nx", "py", "ny", "pz", "nz"] {
        let img = image::open(out.join(format!("sky_{face}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (32, 32), "{face}");
    }
    // The zenith face is sky; the nadir face is the ground below the horizon, darker.
    let mean = |face: &str| -> f32 {
        let img = image::open(out.join(format!("sky_{face}.png")))
            .unwrap()
            .to_luma8();
        img.pixels().map(|p| p.0[0] as f32).sum::<f32>() / (32.0 * 32.0)
    };
    assert!(mean("pz") > mean("nz"), "{} {}", mean("pz"), mean("nz"));
    // A bad size is refused, naming the flag.
    let bad = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .args(["sky", "--size", "15", "--style"])
        .arg(data("styles/venice_sunset.png"))
        .arg("--out")
        .arg(dir.path().join("bad"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--size"), "{err}");
}
