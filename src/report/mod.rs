//! `OUT/report.html`: a finished stylize run to look at in a browser, opened from disk. It holds
//! the summary figures, `stylecity eval`'s metrics once it has run on OUT, the viewer's
//! screenshot, the before/after previews, the style image and the patches the levels drew from
//! it, the loss curves per term with the level boundaries, the stage times and the settings.
//! Images are referenced relatively inside OUT and the plots are inline SVG, so it needs no
//! network.

mod plot;

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::render::plan::ViewPlan;
use crate::render::preview;
use crate::stylize::checkpoint::State;
use crate::stylize::patches;
use crate::stylize::{StylizeConfig, StylizeReport};

/// Long side of the style image as the report shows it.
const STYLE_SIDE: u32 = 512;

/// What a run leaves for its report.
pub struct Run<'a> {
    /// Settings of the run: the loss weights beside the curves, the patch-bank crops, and the
    /// full dump at the end.
    pub cfg: &'a StylizeConfig,
    /// Run's summary figures and stage times.
    pub report: &'a StylizeReport,
    /// The loss histories, and the view each step trained on.
    pub state: &'a State,
    /// The plan those views are from (their levels).
    pub views: &'a ViewPlan,
    /// Style image at full size; the report shows it scaled to a long side of at most 512 pixels and cuts
    /// the patch bank's crops from it.
    pub style: &'a image::RgbImage,
}

/// Writes `root/report.html` and the style images it shows (`root/report/`); returns the page.
pub fn write(root: &Path, run: &Run<'_>) -> Result<PathBuf> {
    let images = root.join("report");
    std::fs::create_dir_all(&images).map_err(|e| Error::io(&images, e))?;
    let mut html = String::new();
    html.push_str(HEAD);
    summary(&mut html, run.report);
    // A resumed run that rewrites its report keeps the metrics an earlier `eval` left.
    let figures = match std::fs::read(root.join(EVAL_FILE)) {
        Ok(bytes) => serde_json::from_slice(&bytes).ok(),
        Err(_) => None,
    };
    html.push_str(&evaluation(figures.as_ref()));
    viewer(&mut html);
    previews(&mut html, root);
    style_images(&mut html, &images, run)?;
    losses(&mut html, run);
    stages(&mut html, run.report);
    let _ = write!(
        html,
        "<h2>Settings</h2>\n<pre>{}</pre>\n</body>\n</html>\n",
        escape(&format!("{:#?}", run.cfg))
    );
    let path = root.join("report.html");
    crate::io::write_atomic(&path, |w| w.write_all(html.as_bytes()))?;
    Ok(path)
}

/// `stylecity eval --run OUT`'s figures, beside the report.
pub const EVAL_FILE: &str = "eval.json";

/// The page's evaluation section lies between these, so that `eval` can replace it in place.
const EVAL_BEGIN: &str = "<!-- eval: begin -->";
const EVAL_END: &str = "<!-- eval: end -->";

/// Records `stylecity eval`'s figures of the run in `root`: writes `root/eval.json` and, when
/// the run has a report, replaces its evaluation section with them.
pub fn add_eval(root: &Path, figures: &serde_json::Map<String, serde_json::Value>) -> Result<()> {
    let json = serde_json::to_vec_pretty(figures).expect("a JSON map serialises");
    crate::io::write_atomic(&root.join(EVAL_FILE), |w| w.write_all(&json))?;
    let page = root.join("report.html");
    let html = match std::fs::read_to_string(&page) {
        Ok(html) => html,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io(&page, e)),
    };
    let section = |html: &str| {
        let begin = html.find(EVAL_BEGIN)?;
        let end = html[begin..].find(EVAL_END)? + begin + EVAL_END.len();
        Some((begin, end))
    };
    let Some((begin, end)) = section(&html) else {
        return Err(Error::format(
            &page,
            "it has no evaluation section (written by an older stylecity?)",
        ));
    };
    let html = format!(
        "{}{}{}",
        &html[..begin],
        evaluation(Some(figures)),
        &html[end..]
    );
    crate::io::write_atomic(&page, |w| w.write_all(html.as_bytes()))
}

/// The evaluation section: eval's figures as a table, or how to get them.
fn evaluation(figures: Option<&serde_json::Map<String, serde_json::Value>>) -> String {
    let mut html = format!("{EVAL_BEGIN}\n<h2>Evaluation</h2>\n");
    match figures {
        Some(m) => {
            html.push_str(
                "<p>From <code>stylecity eval --run OUT</code> on the before/after previews \
                 above.</p>\n<table>\n",
            );
            for (k, v) in m {
                let _ = writeln!(
                    html,
                    "<tr><th>{}</th><td class=\"n\">{}</td></tr>",
                    escape(k),
                    escape(&v.to_string())
                );
            }
            html.push_str("</table>\n");
        }
        None => html.push_str(
            "<p>Not measured yet: <code>stylecity eval --run OUT --style STYLE</code> \
             fills this section.</p>\n",
        ),
    }
    html.push_str(EVAL_END);
    html.push('\n');
    html
}

const HEAD: &str = "<!doctype html>
<html>
<head>
<meta charset=\"utf-8\">
<title>stylecity run</title>
<style>
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; } td, th { padding: 2px 12px; text-align: left; }
tr:nth-child(even) { background: #f2f2f2; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
figure { display: inline-block; margin: 4px; vertical-align: top; } figcaption { font-size: 90%; color: #555; }
img { max-width: 100%; image-rendering: auto; } .pair img { width: 512px; max-width: 49%; }
pre { background: #f6f6f6; padding: 8px; font-size: 85%; overflow-x: auto; }
</style>
</head>
<body>
<h1>stylecity run</h1>
";

fn summary(html: &mut String, r: &StylizeReport) {
    let mut rows: Vec<(&str, String)> = vec![
        ("scene written", r.scene_out.display().to_string()),
        ("regions (textures)", r.regions.to_string()),
        (
            "texels / baked",
            format!("{} / {}", r.texels, r.texels_baked),
        ),
        ("field parameters", r.field_params.to_string()),
        ("planned views", r.views.to_string()),
        (
            "distillation",
            format!("{} steps, {:.2} dB PSNR", r.distill_steps, r.psnr_db),
        ),
        ("style steps", r.style_steps.to_string()),
        (
            "scene labels / style labels",
            format!("{} / {}", r.labels, r.style_labels),
        ),
        ("sky", r.sky.clone()),
    ];
    if let Some(at) = r.resumed_at {
        rows.push(("resumed at step", at.to_string()));
    }
    if r.skipped_meshes > 0 {
        rows.push((
            "skipped (no UVs or texture)",
            format!(
                "{} meshes, {} triangles",
                r.skipped_meshes, r.skipped_triangles
            ),
        ));
    }
    for (name, (start, end)) in [
        ("content loss", r.content_loss),
        ("style loss", r.style_loss),
        ("semantic loss", r.semantic_loss),
        ("colour loss", r.colour_loss),
        ("photoreal loss", r.photoreal_loss),
    ] {
        rows.push((
            name,
            format!("{start:.4} → {end:.4} (first → last five steps, or halves)"),
        ));
    }
    // Terms only some runs have: the seam term needs seams, the CLIP term a prompt, L_edited and
    // the keep term an edit.
    for (name, (start, end)) in [
        ("seam loss", r.seam_loss),
        ("clip loss", r.clip_loss),
        ("edited-view loss", r.edited_loss),
        ("kept loss", r.kept_loss),
    ] {
        if start != 0.0 || end != 0.0 {
            rows.push((
                name,
                format!("{start:.4} → {end:.4} (first → last five steps, or halves)"),
            ));
        }
    }
    if r.seam_pairs > 0 {
        let (original, baked) = r.seam_delta;
        rows.push((
            "seam_delta (ΔE*ab across seams)",
            format!(
                "{original:.2} original → {baked:.2} baked, {} pairs",
                r.seam_pairs
            ),
        ));
    }
    html.push_str("<h2>Summary</h2>\n<table>\n");
    for (k, v) in rows {
        let _ = writeln!(
            html,
            "<tr><th>{}</th><td>{}</td></tr>",
            escape(k),
            escape(&v)
        );
    }
    html.push_str("</table>\n");
}

/// The viewer check writes its screenshot after the run (`tools/viewer_check.sh OUT
/// OUT/viewer.png`, as the demo does); until then the figure hides itself.
fn viewer(html: &mut String) {
    html.push_str(
        "<figure id=\"viewer\"><h2>In CesiumJS</h2>\
         <img src=\"viewer.png\" alt=\"viewer screenshot\" \
         onerror=\"document.getElementById('viewer').hidden = true\">\
         <figcaption>The stylized scene in CesiumJS (headless Chromium), taken by \
         <code>tools/viewer_check.sh OUT OUT/viewer.png</code>.</figcaption></figure>\n",
    );
}

fn previews(html: &mut String, root: &Path) {
    html.push_str("<h2>Before and after</h2>\n");
    let dir = root.join("previews");
    let mut i = 0;
    while dir.join(format!("before_{i:02}.png")).exists() {
        let _ = writeln!(
            html,
            "<div class=\"pair\"><figure><img src=\"previews/before_{i:02}.png\" alt=\"before\">\
             <figcaption>view {i}: before</figcaption></figure><figure>\
             <img src=\"previews/after_{i:02}.png\" alt=\"after\">\
             <figcaption>view {i}: after</figcaption></figure></div>"
        );
        i += 1;
    }
    if i == 0 {
        html.push_str("<p>No previews were written.</p>\n");
    }
}

fn style_images(html: &mut String, images: &Path, run: &Run<'_>) -> Result<()> {
    let (w, h) = run.style.dimensions();
    let k = (STYLE_SIDE as f32 / w.max(h) as f32).min(1.0);
    let shown = image::imageops::resize(
        run.style,
        ((w as f32 * k).round() as u32).max(1),
        ((h as f32 * k).round() as u32).max(1),
        image::imageops::FilterType::Triangle,
    );
    preview::write_png(&shown, &images.join("style.png"))?;
    html.push_str("<h2>Style</h2>\n<figure><img src=\"report/style.png\" alt=\"style image\">");
    let _ = writeln!(
        html,
        "<figcaption>the style image, {w}×{h}</figcaption></figure>"
    );
    html.push_str("<h3>Patch bank</h3>\n");
    let cfg = run.cfg;
    // The crops the style stage's bank holds (stylize::patches, seeded alike); each view trained
    // against the one whose self-similarity was nearest its own.
    for (k, crop) in patches::crops(w, h, cfg.style_patches, cfg.seed)
        .into_iter()
        .enumerate()
    {
        let name = format!("patch_{k}.png");
        let patch = patches::cut(run.style, None, crop);
        preview::write_png(&patch.rgb.to_image(), &images.join(&name))?;
        let _ = writeln!(
            html,
            "<figure><img src=\"report/{name}\" alt=\"patch\" style=\"width:160px\">\
             <figcaption>patch {k}: {}×{} at ({}, {})</figcaption></figure>",
            crop.width, crop.height, crop.x, crop.y
        );
    }
    Ok(())
}

/// The steps at which a level after the first begins.
fn level_starts(run: &Run<'_>) -> Vec<usize> {
    let level = |i: usize| {
        let view = run.state.views.get(i).copied()? as usize;
        run.views.views.get(view).map(|v| v.level)
    };
    (1..run.state.views.len())
        .filter(|&i| level(i) != level(i - 1))
        .collect()
}

fn losses(html: &mut String, run: &Run<'_>) {
    let s = run.state;
    let cfg = run.cfg;
    html.push_str("<h2>Losses</h2>\n<p>Per style step; dashed lines are level boundaries.</p>\n");
    let starts = level_starts(run);
    for (name, weight, values) in [
        ("content", Some(cfg.content_weight), &s.content_loss),
        ("style", Some(cfg.style_weight), &s.style_loss),
        ("semantic", Some(cfg.semantic_weight), &s.semantic_loss),
        ("colour", Some(cfg.colour_weight), &s.colour_loss),
        ("photoreal", Some(cfg.photoreal_weight), &s.photoreal_loss),
        ("seam", Some(cfg.seam_weight), &s.seam_loss),
        ("clip", cfg.text.as_ref().map(|t| t.weight), &s.clip_loss),
        // An edit run's weights are the edit's (`stylecity edit --edit-weight`,
        // `--keep-weight`), not settings.
        ("edited-view", None, &s.edited_loss),
        ("kept", None, &s.kept_loss),
    ] {
        let title = match weight {
            Some(w) => format!("{name} loss (weight {w})"),
            None => format!("{name} loss"),
        };
        if values.iter().all(|&v| v == 0.0) {
            let _ = writeln!(html, "<p>{}: off or zero throughout.</p>", escape(&title));
            continue;
        }
        match plot::curve(&title, values, &starts) {
            Ok(svg) => {
                let _ = writeln!(html, "<div>{svg}</div>");
            }
            Err(e) => {
                let _ = writeln!(html, "<p>{}: no plot ({})</p>", escape(&title), escape(&e));
            }
        }
    }
}

fn stages(html: &mut String, r: &StylizeReport) {
    html.push_str("<h2>Stage times</h2>\n<table>\n<tr><th>stage</th><th>seconds</th></tr>\n");
    for (stage, s) in &r.stages {
        let _ = writeln!(html, "<tr><td>{stage}</td><td class=\"n\">{s:.1}</td></tr>");
    }
    html.push_str("</table>\n");
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_dir() -> (tempfile::TempDir, StylizeConfig, StylizeReport, State) {
        let dir = tempfile::tempdir().unwrap();
        let previews = dir.path().join("previews");
        std::fs::create_dir_all(&previews).unwrap();
        for name in [
            "before_00.png",
            "after_00.png",
            "before_01.png",
            "after_01.png",
        ] {
            std::fs::write(previews.join(name), b"").unwrap();
        }
        let cfg = StylizeConfig {
            levels: 3,
            steps_per_level: Some(7),
            style_patches: 2,
            resolution: 64,
            ..StylizeConfig::default()
        };
        let report = StylizeReport {
            style_steps: 21,
            stages: vec![("distill", 1.25), ("total", 9.5)],
            labels: "heuristic<&>".into(),
            ..StylizeReport::default()
        };
        let mut state = State::new("test".into());
        state.content_loss = (0..21).map(|i| 100.0 / (i + 1) as f32).collect();
        state.style_loss = (0..21).map(|i| 5e7 - i as f32 * 1e6).collect();
        state.semantic_loss = vec![0.0; 21];
        // Views 0-6 are level 0, 7-13 level 1, 14-20 level 2; each step its own view.
        state.views = (0..21).collect();
        (dir, cfg, report, state)
    }

    fn plan() -> ViewPlan {
        let camera = crate::render::Camera {
            eye: glam::Vec3::ONE,
            target: glam::Vec3::ZERO,
            up: glam::Vec3::Z,
            fov_y: 1.0,
            aspect: 1.0,
            near: 0.1,
            far: 10.0,
        };
        let views = (0..21)
            .map(|i| {
                let kind = crate::render::plan::ViewKind::Pivot;
                crate::render::View::new(i, i / 7, kind, Vec::new(), camera, 64)
            })
            .collect();
        ViewPlan {
            version: 1,
            origin: [0.0; 3],
            up: [0.0, 0.0, 1.0],
            width: 64,
            height: 64,
            config: crate::render::PlanConfig::default(),
            views,
        }
    }

    #[test]
    fn the_page_shows_the_run_and_fetches_nothing() {
        let (dir, cfg, report, state) = run_dir();
        let style = image::RgbImage::from_fn(300, 200, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let views = plan();
        let run = Run {
            cfg: &cfg,
            report: &report,
            state: &state,
            views: &views,
            style: &style,
        };
        assert_eq!(level_starts(&run), [7, 14]);
        let page = std::fs::read_to_string(write(dir.path(), &run).unwrap()).unwrap();
        for want in [
            "previews/before_01.png",
            "previews/after_01.png",
            "viewer.png",
            "report/style.png",
            "report/patch_2.png",
            "<td class=\"n\">1.2</td>",
            "heuristic&lt;&amp;&gt;",
            "resolution: 64",
            "semantic loss (weight 0.1): off or zero throughout",
        ] {
            assert!(page.contains(want), "report.html lacks {want:?}");
        }
        assert!(!page.contains("previews/before_02.png"));
        // Two plots (content, style); the photoreal and semantic terms were zero.
        assert_eq!(page.matches("<svg").count(), 2);
        // Nothing is loaded from a network: the only URLs are SVG's namespace.
        let urls = page.matches("http").count();
        assert_eq!(urls, page.matches("http://www.w3.org/").count(), "{page}");
        // The bank's patches: the whole image and `style_patches` crops.
        for k in 0..4 {
            let file = dir.path().join(format!("report/patch_{k}.png"));
            assert_eq!(file.is_file(), k < 3, "{}", file.display());
        }
        let shown = image::open(dir.path().join("report/style.png")).unwrap();
        assert_eq!((shown.width(), shown.height()), (300, 200));
    }

    /// `report.html` of the run, with a plain style image and [`plan`]'s views.
    fn write_page(
        dir: &Path,
        cfg: &StylizeConfig,
        report: &StylizeReport,
        state: &State,
    ) -> PathBuf {
        let style = image::RgbImage::from_pixel(64, 48, image::Rgb([200, 120, 40]));
        let views = plan();
        let run = Run {
            cfg,
            report,
            state,
            views: &views,
            style: &style,
        };
        write(dir, &run).unwrap()
    }

    #[test]
    fn an_edit_run_plots_its_edited_view_and_keep_terms() {
        let (dir, cfg, mut report, mut state) = run_dir();
        state.edited_loss = (0..21).map(|i| 3.0 - i as f32 * 0.1).collect();
        state.kept_loss = (0..21).map(|i| 19.0 + i as f32 * 0.05).collect();
        report.edited_loss = (2.8, 1.2);
        report.kept_loss = (19.1, 19.9);
        let page = std::fs::read_to_string(write_page(dir.path(), &cfg, &report, &state)).unwrap();
        for want in [
            "edited-view loss</th><td>2.8000 → 1.2000",
            "kept loss</th><td>19.1000 → 19.9000",
        ] {
            assert!(page.contains(want), "report.html lacks {want:?}");
        }
        // Content, style, and the edit's two terms.
        assert_eq!(page.matches("<svg").count(), 4);
    }

    #[test]
    fn eval_fills_the_evaluation_section_in_place() {
        let (dir, cfg, report, state) = run_dir();
        let page = write_page(dir.path(), &cfg, &report, &state);
        let html = std::fs::read_to_string(&page).unwrap();
        assert!(html.contains("Not measured yet"), "{html}");
        let figures = |essim: f64| {
            let mut m = serde_json::Map::new();
            m.insert("pairs".into(), serde_json::json!(3));
            m.insert("essim".into(), serde_json::json!(essim));
            m
        };
        add_eval(dir.path(), &figures(0.8125)).unwrap();
        add_eval(dir.path(), &figures(0.9375)).unwrap();
        let html = std::fs::read_to_string(&page).unwrap();
        assert_eq!(html.matches(EVAL_BEGIN).count(), 1, "{html}");
        assert_eq!(html.matches(EVAL_END).count(), 1, "{html}");
        assert!(
            html.contains("<th>essim</th><td class=\"n\">0.9375</td>"),
            "{html}"
        );
        assert!(!html.contains("0.8125") && !html.contains("Not measured yet"));
        // The rest of the page is untouched, and a report rewritten later keeps the figures.
        assert!(html.contains("previews/after_01.png") && html.ends_with("</html>\n"));
        write_page(dir.path(), &cfg, &report, &state);
        assert!(std::fs::read_to_string(&page).unwrap().contains("0.9375"));
        // A page without the section is refused rather than appended to.
        std::fs::write(&page, "<html></html>").unwrap();
        let e = add_eval(dir.path(), &figures(0.5)).unwrap_err().to_string();
        assert!(e.contains("no evaluation section"), "{e}");
    }

    #[test]
    fn a_curve_marks_every_level_boundary() {
        let values: Vec<f32> = (0..25).map(|i| (i as f32 * 0.3).sin() + 2.0).collect();
        let svg = plot::curve("content", &values, &[7, 14, 21]).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..80.min(svg.len())]);
        // Boundaries after steps 7, 14 and 21; each dashed line is drawn as separate dashes.
        let plain = plot::curve("content", &values, &[]).unwrap();
        let dashes = svg.matches("<polyline").count() - plain.matches("<polyline").count();
        assert!(dashes >= 3, "{dashes} dash segments");
        let one_level = plot::curve("content", &values, &[100]).unwrap();
        assert_eq!(
            one_level.matches("<polyline").count(),
            plain.matches("<polyline").count()
        );
        assert!(svg.contains("content"));
    }
}
