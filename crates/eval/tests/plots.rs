//! Plots on real data: the files are written (to `$SSP_PLOT_DIR` if set, to look at them, else
//! to a temporary folder), decode, have the figure's size and contain the colour-map colours.

use ssp_eval::compare::{compare, CompareOptions};
use ssp_eval::input::{load_ground_truth, load_pair, LoadOptions};
use ssp_eval::{ape, plot, AlignmentKind, Relation};
use std::path::PathBuf;

/// The data folder, if it holds every path of `needed`.
fn data(needed: &[&str]) -> Option<PathBuf> {
    for rel in needed {
        ssp_testdata::shared(rel)?;
    }
    Some(ssp_testdata::data_dir())
}

fn out_dir() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("SSP_PLOT_DIR") {
        Some(d) => {
            std::fs::create_dir_all(&d).unwrap();
            (None, PathBuf::from(d))
        }
        None => {
            let t = tempfile::tempdir().unwrap();
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

#[test]
fn ape_figure_png_and_svg() {
    let Some(d) = data(&["evo"]) else { return };
    let (_keep, out) = out_dir();
    let p = load_pair(
        &d.join("evo/KITTI_00_gt.txt"),
        &d.join("evo/KITTI_00_ORB.txt"),
        &LoadOptions::default(),
    )
    .unwrap();
    let r = ape(
        &p.reference,
        &p.estimate,
        AlignmentKind::Sim3,
        Relation::Trans,
    )
    .unwrap();
    let png = out.join("ape_kitti00_orb.png");
    let svg = out.join("ape_kitti00_orb.svg");
    plot::plot_ape(&png, &p.reference, &r, None, "APE KITTI 00 ORB (Sim3)", "m").unwrap();
    plot::plot_ape(&svg, &p.reference, &r, None, "APE KITTI 00 ORB (Sim3)", "m").unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1400, 640));
    // The low and high ends of the colour map appear (colour bar of 100 steps).
    let lo = plot::colormap(0.0);
    let hi = plot::colormap(0.99);
    let has = |c: plotters::style::RGBColor| img.pixels().any(|p| p.0 == [c.0, c.1, c.2]);
    assert!(has(lo) && has(hi));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.contains("error over time"));
    assert!(plot::plot_ape(&out.join("x.jpg"), &p.reference, &r, None, "t", "m").is_err());
}

#[test]
fn box_plot_of_paper_runs() {
    let Some(d) = data(&["kitti/poses/06.txt", "ssp_paper_runs/06"]) else {
        return;
    };
    let (_keep, out) = out_dir();
    let load = LoadOptions {
        gt_times: Some(d.join("kitti/poses/06_times.txt")),
        ..LoadOptions::default()
    };
    let gt = load_ground_truth(&d.join("kitti/poses/06.txt"), &load).unwrap();
    let runs = |g: &str| -> Vec<PathBuf> {
        (0..10)
            .map(|i| d.join(format!("ssp_paper_runs/06/{g}/{i}.txt")))
            .collect()
    };
    let groups = vec![
        ("orb".to_string(), runs("orb")),
        ("sp".to_string(), runs("sp")),
        ("ssp".to_string(), runs("ssp")),
    ];
    let c = compare(&gt, &groups, &load, &CompareOptions::default()).unwrap();
    let data: Vec<(String, Vec<f64>)> = c
        .groups
        .iter()
        .map(|g| (g.name.clone(), g.runs.clone()))
        .collect();
    let png = out.join("box_kitti06.png");
    plot::plot_box(
        &png,
        &data,
        "APE mean [m]",
        "KITTI 06, per-run APE mean (Sim3)",
    )
    .unwrap();
    plot::plot_box(
        &out.join("box_kitti06.svg"),
        &data,
        "APE mean [m]",
        "KITTI 06",
    )
    .unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (800, 600));
    assert!(plot::plot_box(&out.join("e.png"), &[("a".into(), vec![])], "y", "t").is_err());
}
