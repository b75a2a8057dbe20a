//! Unit tests of [`super`].

use super::*;

/// Raw maps of `hc x wc` cells whose logits make pixel `(x, y)` of each listed peak have
/// probability close to its given value and the rest near zero.
fn raw_with_peaks(hc: usize, wc: usize, peaks: &[(usize, usize, f32)]) -> RawMaps {
    let plane = hc * wc;
    let mut logits = vec![-10.0f32; DETECTOR_CHANNELS * plane];
    for cell in 0..plane {
        logits[CELL_PIXELS * plane + cell] = 10.0; // dustbin wins by default
    }
    for &(x, y, logit) in peaks {
        let cell = (y / CELL) * wc + x / CELL;
        let c = (y % CELL) * CELL + x % CELL;
        logits[c * plane + cell] = logit;
    }
    let dim = 4;
    let mut descriptors = vec![0.0f32; plane * dim];
    for cell in 0..plane {
        descriptors[cell * dim] = cell as f32;
        descriptors[cell * dim + 1] = 1.0;
    }
    RawMaps {
        hc,
        wc,
        logits,
        dim,
        descriptors,
    }
}

#[test]
fn heatmap_is_softmax_with_depth_to_space() {
    let raw = raw_with_peaks(2, 3, &[(13, 6, 10.0)]);
    let heat = heatmap(&raw.logits, 2, 3);
    // Cell (0, 1) has two equal logits of 10 (pixel and dustbin) and 63 of -10.
    let z = 2.0 * 10f32.exp() + 63.0 * (-10f32).exp();
    let expect = 10f32.exp() / z;
    assert!((heat[6 * 24 + 13] - expect).abs() < 1e-6);
    let mut total = 0.0;
    for y in 0..8 {
        for x in 8..16 {
            total += heat[y * 24 + x];
        }
    }
    // The 64 pixel probabilities plus the dustbin's sum to one.
    assert!((total + expect - 1.0).abs() < 1e-5, "{total}");
}

#[test]
fn nms_is_greedy_by_score_and_border_applies() {
    // Three peaks: A strong, B within 4 px of A (suppressed), C 5 px from A (kept), D on the
    // border (removed with border 4).
    let raw = raw_with_peaks(
        4,
        4,
        &[
            (12, 12, 14.0),
            (15, 14, 13.0),
            (17, 12, 12.0),
            (2, 20, 15.0),
        ],
    );
    let cfg = PostConfig {
        border: 4,
        ..PostConfig::default()
    };
    let (kps, desc) = postprocess(&raw, 32, 32, &cfg).unwrap();
    let pos: Vec<(f32, f32)> = kps.iter().map(|k| (k.x, k.y)).collect();
    // C is alone in its cell, so its softmax probability is higher than A's (A shares its
    // cell with B): C first, then A; B lies within 4 px of both.
    assert_eq!(pos, vec![(17.0, 12.0), (12.0, 12.0)]);
    assert!(kps[0].score > kps[1].score);
    assert_eq!(desc.len(), 2 * 4);
    let cfg0 = PostConfig {
        border: 0,
        nms_radius: 0,
        ..PostConfig::default()
    };
    let (kps, _) = postprocess(&raw, 32, 32, &cfg0).unwrap();
    assert_eq!(kps.len(), 4);
    assert_eq!((kps[0].x, kps[0].y), (2.0, 20.0));
}

#[test]
fn candidates_in_padding_are_ignored() {
    let raw = raw_with_peaks(2, 2, &[(14, 3, 12.0), (3, 3, 11.0)]);
    let cfg = PostConfig {
        border: 0,
        ..PostConfig::default()
    };
    let (kps, _) = postprocess(&raw, 13, 16, &cfg).unwrap();
    assert_eq!(kps.len(), 1);
    assert_eq!((kps[0].x, kps[0].y), (3.0, 3.0));
}

#[test]
fn top_k_and_uniform_grid() {
    // Many strong points packed in the top-left, a few weak ones elsewhere.
    let mut peaks = vec![];
    for i in 0..4 {
        for j in 0..4 {
            peaks.push((4 + 10 * i, 4 + 10 * j, 14.0 + 0.01 * (i * 4 + j) as f32));
        }
    }
    peaks.push((100, 100, 9.0));
    peaks.push((100, 20, 8.5));
    let raw = raw_with_peaks(16, 16, &peaks);
    let base = PostConfig {
        border: 0,
        top_k: Some(3),
        ..PostConfig::default()
    };
    let (kps, _) = postprocess(&raw, 128, 128, &base).unwrap();
    assert_eq!(kps.len(), 3);
    assert!(kps.iter().all(|k| k.x < 40.0 && k.y < 40.0));
    let uni = PostConfig {
        grid: Some(GridSelection { cell: 64 }),
        ..base
    };
    let (kps, _) = postprocess(&raw, 128, 128, &uni).unwrap();
    assert_eq!(kps.len(), 3);
    // One point from each occupied 64-px cell.
    assert!(kps.iter().any(|k| k.x == 100.0 && k.y == 100.0));
    assert!(kps.iter().any(|k| k.x == 100.0 && k.y == 20.0));
    assert!(kps.windows(2).all(|w| w[0].score >= w[1].score));
}

#[test]
fn subpixel_moves_toward_the_mass() {
    // Two neighbouring pixels in the same cell with equal logits: soft-argmax lands halfway.
    let raw = raw_with_peaks(2, 2, &[(5, 5, 12.0), (6, 5, 12.0)]);
    let cfg = PostConfig {
        border: 0,
        nms_radius: 0,
        subpixel: true,
        top_k: Some(1),
        ..PostConfig::default()
    };
    let (kps, _) = postprocess(&raw, 16, 16, &cfg).unwrap();
    assert!(
        (kps[0].x - 5.5).abs() < 1e-3 && (kps[0].y - 5.0).abs() < 1e-3,
        "{kps:?}"
    );
}

#[test]
fn bilinear_and_bicubic_sampling_conventions() {
    // Descriptor map whose first component is the cell column index: sampling recovers the
    // continuous coordinate of each convention.
    let (hc, wc, dim) = (3, 5, 2);
    let mut descriptors = vec![0.0f32; hc * wc * dim];
    for i in 0..hc {
        for j in 0..wc {
            descriptors[(i * wc + j) * dim] = j as f32;
            descriptors[(i * wc + j) * dim + 1] = 100.0;
        }
    }
    let raw = RawMaps {
        hc,
        wc,
        logits: vec![0.0; DETECTOR_CHANNELS * hc * wc],
        dim,
        descriptors,
    };
    let ratio = |d: &[f32]| d[0] / d[1] * 100.0;
    let x = 20.0f32;
    let d = sample_descriptors(&raw, &[(x, 8.0)], Sampling::Bilinear).unwrap();
    let u_ml = x * (wc as f32 - 1.0) / (wc * CELL) as f32;
    assert!((ratio(&d) - u_ml).abs() < 1e-4);
    let d = sample_descriptors(&raw, &[(x, 8.0)], Sampling::Bicubic).unwrap();
    // Keys' kernel written in its textbook piecewise form, summed over the 4 taps.
    let keys = |t: f32| {
        let (t, a) = (t.abs(), BICUBIC_A);
        if t <= 1.0 {
            (a + 2.0) * t.powi(3) - (a + 3.0) * t * t + 1.0
        } else if t < 2.0 {
            a * t.powi(3) - 5.0 * a * t * t + 8.0 * a * t - 4.0 * a
        } else {
            0.0
        }
    };
    let u_c = (x + 0.5) / 8.0 - 0.5;
    let expect: f32 = (1..=4).map(|j| keys(u_c - j as f32) * j as f32).sum();
    assert!(
        (ratio(&d) - expect).abs() < 1e-4,
        "{} vs {expect}",
        ratio(&d)
    );
    let n: f32 = d.iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-5);
    // At a cell centre (x = 8 j + 3.5) bicubic returns that cell's descriptor.
    let d = sample_descriptors(&raw, &[(19.5, 8.0)], Sampling::Bicubic).unwrap();
    assert!((ratio(&d) - 2.0).abs() < 1e-5);
}

#[test]
fn fast_exp_matches_std_exp() {
    let mut worst = 0.0f64;
    for k in 0..87_000 {
        let x = -(k as f32) * 1e-3;
        let got = f64::from(exp_nonpositive(x));
        let want = f64::from(x).exp();
        worst = worst.max((got - want).abs() / want);
    }
    assert!(worst < 3e-7, "worst relative error {worst}");
    assert_eq!(exp_nonpositive(0.0), 1.0);
    // Clamped below -87.
    assert!(exp_nonpositive(-1000.0) > 0.0 && exp_nonpositive(-1000.0) < 2e-38);
}

/// The fused softmax + threshold + NMS gives what the textbook route gives: an f64 softmax
/// heatmap, every pixel above threshold sorted by score (raster order on ties), and greedy
/// suppression of any candidate within the square of radius r of a kept one.
#[test]
fn fused_detection_matches_the_heatmap_route() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (hc, wc, width, height) = (6, 9, 70, 45);
    let plane = hc * wc;
    let mut logits: Vec<f32> = (0..DETECTOR_CHANNELS * plane)
        .map(|_| rng.random_range(-3.0..3.0))
        .collect();
    for cell in 0..plane {
        logits[CELL_PIXELS * plane + cell] += 2.0;
    }
    let raw = RawMaps {
        hc,
        wc,
        logits: logits.clone(),
        dim: 2,
        descriptors: vec![1.0; 2 * plane],
    };
    let (threshold, radius) = (0.02f32, 3usize);
    let cfg = PostConfig {
        threshold,
        nms_radius: radius,
        border: 0,
        ..PostConfig::default()
    };
    let (kps, _) = postprocess(&raw, width, height, &cfg).unwrap();
    // Textbook route.
    let w8 = wc * CELL;
    let mut heat = vec![0.0f64; hc * CELL * w8];
    for i in 0..hc {
        for j in 0..wc {
            let cell = i * wc + j;
            let v: Vec<f64> = (0..DETECTOR_CHANNELS)
                .map(|c| f64::from(logits[c * plane + cell]))
                .collect();
            let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = v.iter().map(|x| (x - m).exp()).sum();
            for c in 0..CELL_PIXELS {
                heat[(i * CELL + c / CELL) * w8 + j * CELL + c % CELL] = (v[c] - m).exp() / z;
            }
        }
    }
    let mut cands = Vec::new();
    for y in 0..height {
        for x in 0..width {
            let p = heat[y * w8 + x];
            if p >= f64::from(threshold) {
                cands.push((x, y, p));
            }
        }
    }
    cands.sort_by(|a, b| b.2.total_cmp(&a.2));
    let mut kept: Vec<(usize, usize, f64)> = Vec::new();
    for c in cands {
        if kept
            .iter()
            .all(|k| k.0.abs_diff(c.0) > radius || k.1.abs_diff(c.1) > radius)
        {
            kept.push(c);
        }
    }
    assert!(kept.len() > 20, "{} points: test too weak", kept.len());
    assert_eq!(kps.len(), kept.len());
    for (k, e) in kps.iter().zip(&kept) {
        assert_eq!((k.x, k.y), (e.0 as f32, e.1 as f32));
        assert!((f64::from(k.score) - e.2).abs() < 1e-6);
    }
    // The public heatmap agrees with the f64 one too.
    let h = heatmap(&logits, hc, wc);
    let worst = h
        .iter()
        .zip(&heat)
        .map(|(a, b)| (f64::from(*a) - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "{worst}");
}

#[test]
fn bad_config_is_rejected() {
    let raw = raw_with_peaks(1, 1, &[]);
    let cfg = PostConfig {
        threshold: f32::NAN,
        ..PostConfig::default()
    };
    assert!(postprocess(&raw, 8, 8, &cfg).is_err());
    let cfg = PostConfig {
        grid: Some(GridSelection { cell: 16 }),
        ..PostConfig::default()
    };
    assert!(postprocess(&raw, 8, 8, &cfg).is_err());
    assert!(postprocess(&raw, 9, 8, &PostConfig::default()).is_err());
}
