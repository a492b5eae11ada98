//! `stylecity eval` end to end on real photos with the real VGG-19 weights.

use std::process::Command;

#[test]
#[cfg_attr(
    not(ci),
    ignore = "needs the real VGG-19 weights (`stylecity weights fetch`); CI runs it"
)]
fn eval_of_identical_folders_is_perfect() {
    let dir = tempfile::tempdir().expect("tempdir");
    let styles = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/data/styles");
    for name in ["before", "after"] {
        let folder = dir.path().join(name);
        std::fs::create_dir(&folder).unwrap();
        for photo in ["city_overcast.png", "field_night.png"] {
            let img = image::open(format!("{styles}/{photo}")).unwrap();
            img.resize_exact(96, 64, image::imageops::FilterType::Triangle)
                .save(folder.join(photo))
                .unwrap();
        }
    }
    let run = Command::new(env!("CARGO_BIN_EXE_stylecity"))
        .arg("eval")
        .arg("--before")
        .arg(dir.path().join("before"))
        .arg("--after")
        .arg(dir.path().join("after"))
        .args(["--style", &format!("{styles}/venice_sunset.png"), "--json"])
        .output()
        .expect("run stylecity");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let figures: serde_json::Value = serde_json::from_slice(&run.stdout).expect("one JSON object");
    assert_eq!(figures["pairs"], 2);
    assert_eq!(figures["essim"], 1.0);
    assert_eq!(figures["perceptual"], 0.0);
    assert_eq!(figures["edge_energy_ratio"], 1.0);
    assert_eq!(figures["style_before"], figures["style_after"]);
    assert!(figures["style_after"].as_f64().unwrap() > 0.0);
}
