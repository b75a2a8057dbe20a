//! Homographic adaptation (SuperPoint §5.2): pseudo ground-truth keypoints for real images.
//!
//! For an image `I` and homographies `H_1 = id, H_2 … H_{N_h}` (sampled per
//! [`crate::warp::sample_homography`]; `I_k(p) = I(H_k p)`), the detector heatmaps
//! `x_k = f(I_k)` are warped back to the frame of `I` and averaged where they are defined:
//! `x̂(q) = Σ_k m_k(q) x_k(H_k⁻¹ q) / Σ_k m_k(q)` (`m_k` = 1 where `H_k⁻¹ q` lies inside `I_k`).
//! Then threshold, greedy NMS by score (radius r: a kept point suppresses its `(2r+1)²`
//! window), border removal; keypoints are written per image as `<stem>.txt` (`x y score`,
//! pixels of the export size), atomically. Images whose output exists are skipped (resumable).
//! Warps are parallel (rayon); the network runs `chunk` warps per forward pass. The random
//! homographies of image `i` come from stream `(seed, i)`, so a resumed export is identical.
//! `stride` labels every `stride`-th image of the sorted listing only (`i` stays the index in
//! the full listing, so a label does not depend on the stride).

use rayon::prelude::*;
use ssp_features::postprocess::{heatmap, CELL};
use ssp_features::weights;
use tch::{Device, Kind, Tensor};

use crate::dataset::{list_images, load_gray, write_keypoints};
use crate::error::{io_err, Result, TrainError};
use crate::recipe::{ExportParams, Recipe};
use crate::rng::stream_rng;
use crate::runner::{progress, setup, Model, RunOptions, TrainPrecision};
use crate::warp::{invert, sample_homography, warp_image};

/// Summary of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportSummary {
    /// Images labelled by this invocation.
    pub labelled: usize,
    /// Images whose labels already existed.
    pub existing: usize,
    /// Unreadable images skipped.
    pub skipped: usize,
}

/// Greedy NMS by score with border removal; returns `(x, y, score)` sorted by score.
pub fn nms(
    heat: &[f32],
    w: usize,
    h: usize,
    threshold: f32,
    radius: usize,
    border: usize,
) -> Vec<(f32, f32, f32)> {
    let mut cand: Vec<(usize, f32)> = heat
        .iter()
        .enumerate()
        .filter(|(_, &v)| v >= threshold)
        .map(|(i, &v)| (i, v))
        .collect();
    cand.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut suppressed = vec![false; w * h];
    let mut out = Vec::new();
    for (i, s) in cand {
        if suppressed[i] {
            continue;
        }
        let (x, y) = (i % w, i / w);
        for yy in y.saturating_sub(radius)..=(y + radius).min(h - 1) {
            for xx in x.saturating_sub(radius)..=(x + radius).min(w - 1) {
                suppressed[yy * w + xx] = true;
            }
        }
        if x >= border && y >= border && x + border < w && y + border < h {
            out.push((x as f32, y as f32, s));
        }
    }
    out
}

/// Aggregated heatmap of one image under `n` homographies; the network runs in `precision`
/// (bf16: CPU autocast with channels-last inputs, the model laid out by
/// [`Model::to_channels_last`]).
#[allow(clippy::too_many_arguments)]
pub fn adapted_heatmap(
    model: &Model,
    precision: TrainPrecision,
    img: &[f32],
    w: usize,
    h: usize,
    p: &ExportParams,
    seed: u64,
    index: u64,
) -> Result<Vec<f32>> {
    let mut rng = stream_rng(seed, index);
    let mut hs = vec![ssp_geometry::Mat3::identity()];
    for _ in 1..p.n_homographies {
        hs.push(sample_homography(&mut rng, &p.homography, w, h)?);
    }
    let (hc, wc) = (h / CELL, w / CELL);
    let mut acc = vec![0.0f32; w * h];
    let mut cnt = vec![0.0f32; w * h];
    let dev = model.vs.device();
    for chunk in hs.chunks(p.chunk) {
        let warped: Vec<(Vec<f32>, Vec<u8>)> =
            chunk.par_iter().map(|H| warp_image(img, w, h, H)).collect();
        let flat: Vec<f32> = warped.iter().flat_map(|(i, _)| i.iter().copied()).collect();
        let logits = tch::no_grad(|| -> Result<Vec<f32>> {
            let x = Tensor::from_slice(&flat)
                .view([chunk.len() as i64, 1, h as i64, w as i64])
                .to_device(dev);
            let x = precision.input(&x)?;
            let _autocast = precision.autocast();
            let o = model.net.forward(&x, false, false);
            Ok(Vec::<f32>::try_from(
                o.logits
                    .to_kind(Kind::Float)
                    .to_device(Device::Cpu)
                    .contiguous()
                    .flatten(0, -1),
            )?)
        })?;
        let per = ssp_features::postprocess::DETECTOR_CHANNELS * hc * wc;
        let back: Vec<(Vec<f32>, Vec<u8>)> = chunk
            .par_iter()
            .enumerate()
            .map(|(k, H)| -> Result<(Vec<f32>, Vec<u8>)> {
                let heat = heatmap(&logits[k * per..(k + 1) * per], hc, wc);
                // Valid pixels of the warped image, then warped back: x_k(H⁻¹ q).
                let masked: Vec<f32> = heat
                    .iter()
                    .zip(&warped[k].1)
                    .map(|(v, &m)| if m == 1 { *v } else { f32::NAN })
                    .collect();
                let H_out_in = invert(H)?;
                let (b, valid) = warp_image(&masked, w, h, &H_out_in);
                Ok((b, valid))
            })
            .collect::<Result<_>>()?;
        for (b, valid) in back {
            for i in 0..w * h {
                if valid[i] == 1 && b[i].is_finite() {
                    acc[i] += b[i];
                    cnt[i] += 1.0;
                }
            }
        }
    }
    Ok(acc
        .iter()
        .zip(&cnt)
        .map(|(a, c)| if *c > 0.0 { a / c } else { 0.0 })
        .collect())
}

/// Runs the export of `recipe` (`[export]`; `opts.out` overrides `export.out` when not empty).
pub fn export(recipe: &Recipe, opts: &RunOptions) -> Result<ExportSummary> {
    let p = recipe
        .export
        .as_ref()
        .ok_or_else(|| TrainError::InvalidConfig {
            name: "export",
            value: "missing".into(),
            reason: "stage export-labels needs an [export] section".into(),
        })?;
    let run = &recipe.run;
    let device = setup(
        opts.device.as_deref().unwrap_or(&run.device),
        opts.threads.or(run.threads),
        run.seed,
    )?;
    let out = if opts.out.as_os_str().is_empty() {
        p.out.clone()
    } else {
        opts.out.clone()
    };
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let meta = weights::read_safetensors(&p.weights, None)?.meta;
    let precision =
        TrainPrecision::parse(opts.precision.as_deref().unwrap_or(&run.precision), device)?;
    let mut model = Model::new(meta.arch, meta.num_classes, device);
    model.init_from(&p.weights)?;
    if precision == TrainPrecision::Bf16 {
        model.to_channels_last()?;
    }
    if p.stride == 0 {
        return Err(TrainError::InvalidConfig {
            name: "export.stride",
            value: "0".into(),
            reason: "must be at least 1".into(),
        });
    }
    // Index in the full listing (the homography stream), so labels do not depend on the stride.
    let files: Vec<(usize, std::path::PathBuf)> = list_images(&p.images)?
        .into_iter()
        .enumerate()
        .step_by(p.stride)
        .collect();
    let pb = progress(files.len() as u64, 0, opts.quiet);
    let mut s = ExportSummary {
        labelled: 0,
        existing: 0,
        skipped: 0,
    };
    for (k, (i, f)) in files.iter().enumerate() {
        pb.set_position(k as u64);
        let i = *i;
        let stem = f
            .file_stem()
            .and_then(|x| x.to_str())
            .unwrap_or("")
            .to_string();
        let target = out.join(format!("{stem}.txt"));
        if target.exists() {
            s.existing += 1;
            continue;
        }
        let Some((img, _, _)) = load_gray(f, p.width, p.height)? else {
            s.skipped += 1;
            continue;
        };
        let heat = adapted_heatmap(
            &model, precision, &img, p.width, p.height, p, run.seed, i as u64,
        )?;
        let kps = nms(
            &heat,
            p.width,
            p.height,
            p.threshold,
            p.nms_radius,
            p.border,
        );
        write_keypoints(&target, &kps)?;
        s.labelled += 1;
    }
    pb.finish();
    if s.labelled + s.existing == 0 {
        return Err(TrainError::EmptyDataset {
            path: p.images.clone(),
            skipped: s.skipped,
        });
    }
    if s.skipped > 0 {
        tracing::warn!(
            "{}: {} unreadable image(s) skipped",
            p.images.display(),
            s.skipped
        );
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nms_is_greedy_and_removes_border() {
        let (w, h) = (12usize, 10usize);
        let mut heat = vec![0.0f32; w * h];
        heat[5 * w + 5] = 0.9;
        heat[5 * w + 7] = 0.5; // within radius 2 of the stronger one
        heat[5 * w + 9] = 0.4; // 4 px away: kept
        heat[w + 1] = 0.8; // border
        let k = nms(&heat, w, h, 0.1, 2, 2);
        assert_eq!(k, vec![(5.0, 5.0, 0.9), (9.0, 5.0, 0.4)]);
    }
}
