//! What a sequence folder holds (camera, baseline, frames, duration, ground truth), after full
//! validation of the layout: `ssp info` and the demo's second step.

use std::path::Path;

use ssp_datasets::kitti::KittiSequence;

use crate::{Context, Result};

/// Opens the sequence (KITTI odometry or KITTI raw layout) and describes it: a JSON object,
/// and the same as an aligned text table.
pub fn describe(sequence: &Path, gt: Option<&Path>) -> Result<(serde_json::Value, String)> {
    let seq = KittiSequence::open(sequence, gt)
        .with_context(|| format!("cannot read sequence {}", sequence.display()))?;
    let c = &seq.camera;
    let baseline = seq.rig.map(|r| r.baseline);
    let gt_len = seq.ground_truth_length();
    let json = serde_json::json!({
        "path": seq.dir,
        "layout": seq.layout,
        "frames": seq.len(),
        "width": c.width,
        "height": c.height,
        "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
        "stereo": seq.rig.is_some(),
        "baseline": baseline,
        "duration_s": seq.duration(),
        "ground_truth": seq.ground_truth.is_some(),
        "ground_truth_path": seq.ground_truth_path,
        "path_length_m": gt_len,
    });
    let mut t = String::new();
    t.push_str(&format!("sequence      {}\n", seq.dir.display()));
    t.push_str(&format!("layout        {:?}\n", seq.layout));
    t.push_str(&format!("frames        {}\n", seq.len()));
    t.push_str(&format!("image size    {}x{}\n", c.width, c.height));
    t.push_str(&format!(
        "camera        fx {:.4}  fy {:.4}  cx {:.4}  cy {:.4}\n",
        c.fx, c.fy, c.cx, c.cy
    ));
    match baseline {
        Some(b) => t.push_str(&format!(
            "stereo        yes, baseline {b:.4} m (bf = {:.4})\n",
            b * c.fx
        )),
        None => t.push_str("stereo        no (monocular)\n"),
    }
    t.push_str(&format!("duration      {:.3} s\n", seq.duration()));
    match (&seq.ground_truth_path, gt_len) {
        (Some(p), Some(len)) => t.push_str(&format!(
            "ground truth  {} ({len:.1} m path)\n",
            p.display()
        )),
        _ => t.push_str("ground truth  none\n"),
    }
    Ok((json, t))
}
