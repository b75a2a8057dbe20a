//! HPatches-style evaluation of feature extractors (DeTone et al. 2018, Table I of the
//! SuperPoint and Semantic SuperPoint papers), following pytorch-superpoint's evaluation code.
//!
//! # Protocol `paper` (default)
//! * Pairs `(1, k)`, `k = 2..6`, of every sequence; every figure is the plain mean over pairs
//!   (the MLE over the pairs where something is repeated, as the reference).
//! * Preprocessing ([`cv::prepare`]): 8-bit grey, `s = max(240 / H, 320 / W)`, top-left crop
//!   `[0, ⌊240 / s⌋) x [0, ⌊320 / s⌋)`, area resize to 320x240; ground truth
//!   `H' = diag(s₂, s₂, 1) H diag(1 / s₁, 1 / s₁, 1)` (the reference uses image 1's `s` for both,
//!   which is the same when the two images have the same size, as in HPatches).
//! * Repeatability / MLE with the 1000 best points of each image and ε = 3 px; homography
//!   estimation by brute-force cross-checked matching and OpenCV's `findHomography` RANSAC with
//!   its defaults (3 px, 2000 iterations, confidence 0.995), correct at ε if the mean corner error
//!   is ≤ ε; matching score `2 · RANSAC inliers / (N1 + N2 visible in image 1)`; NN mAP with
//!   mutual nearest neighbours (`d < 1.2`), positives = RANSAC inliers of those matches, score
//!   `max(d) − d`, scikit-learn's average precision, 0 without positives. See [`metrics`].
//!
//! # Protocol `gt`
//! Same, but a match is correct when `‖w(H', p₁) − p₂‖ < 3 px` (ground truth instead of RANSAC
//! inliers) for the matching score and the NN mAP. Homography estimation is unchanged.
//!
//! # Flags
//! A pair is counted in every mean whatever happens and flagged when an image has no keypoint,
//! when fewer than 4 matches make the homography inestimable (all ε then count as failures), or
//! when nothing is repeated (MLE undefined for that pair).
//!
//! The OpenCV parts (preprocessing, matching, RANSAC) and the driver are behind the cargo
//! feature `hpatches`; the metrics and the aggregation are plain Rust.
//!
//! Partial: the comparison against the reference Python code run on the same images has not
//! been made (no Python/OpenCV/scikit-learn environment on the build machine); the options
//! `repo_grey` and `repo_ms_denominator` of [`EvalConfig`] reproduce the reference's two known
//! quirks for that comparison. Binary descriptors in the NN mAP use our documented extension
//! ([`metrics`]).

pub mod metrics;
pub mod subpixel;

#[cfg(feature = "hpatches")]
pub mod cv;
#[cfg(feature = "hpatches")]
pub mod pipeline;

pub use metrics::{DescriptorRows, Point, CORNER_THRESHOLDS};

use ssp_datasets::hpatches::SequenceKind;

/// How a match is declared correct for the matching score and the NN mAP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// RANSAC inliers, as pytorch-superpoint.
    #[default]
    Paper,
    /// Ground-truth homography within 3 px.
    Gt,
}

impl Protocol {
    /// Parses `paper` or `gt`.
    pub fn parse(s: &str) -> crate::Result<Self> {
        match s {
            "paper" => Ok(Self::Paper),
            "gt" => Ok(Self::Gt),
            o => Err(crate::EvalError::Invalid(format!(
                "unknown protocol `{o}` (expected paper or gt)"
            ))),
        }
    }

    /// Name used in tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Gt => "gt",
        }
    }
}

/// Size the images are brought to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Resize {
    /// Crop and area-resize to `width x height` (the paper: 320x240).
    To {
        /// Target width.
        width: usize,
        /// Target height.
        height: usize,
    },
    /// Native resolution.
    None,
}

/// The paper's evaluation size, 320x240.
pub const PAPER_SIZE: Resize = Resize::To {
    width: 320,
    height: 240,
};

impl Resize {
    /// Parses `HxW` (`240x320`, height first as the issue writes it) or `none`.
    pub fn parse(s: &str) -> crate::Result<Self> {
        if s == "none" {
            return Ok(Self::None);
        }
        let bad = || {
            crate::EvalError::Invalid(format!(
                "bad --resize `{s}` (expected HEIGHTxWIDTH such as 240x320, or none)"
            ))
        };
        let (h, w) = s.split_once('x').ok_or_else(bad)?;
        let (h, w): (usize, usize) = (h.parse().map_err(|_| bad())?, w.parse().map_err(|_| bad())?);
        if h < metrics_min_side() || w < metrics_min_side() {
            return Err(bad());
        }
        Ok(Self::To {
            width: w,
            height: h,
        })
    }
}

/// Smallest accepted resize side (the extractors need at least a few 8x8 cells).
const fn metrics_min_side() -> usize {
    16
}

/// Options of an evaluation run.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EvalConfig {
    /// Correctness of matches.
    pub protocol: Protocol,
    /// Image size.
    pub resize: Resize,
    /// Reproduce the reference's grey conversion of BGR data as if it were RGB
    /// (`0.299 B + 0.587 G + 0.114 R`).
    pub repo_grey: bool,
    /// Reproduce the reference's `(y, x)` mix-up in the matching-score denominator
    /// ([`metrics::visible_in_image1`]).
    pub repo_ms_denominator: bool,
    /// Points per image kept in repeatability.
    pub repeatability_top_k: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            protocol: Protocol::Paper,
            resize: PAPER_SIZE,
            repo_grey: false,
            repo_ms_denominator: false,
            repeatability_top_k: metrics::REPEATABILITY_TOP_K,
        }
    }
}

/// Why a pair is flagged (it still counts in every mean).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct PairFlags {
    /// Image 1 gave no keypoint.
    pub no_keypoints1: bool,
    /// Image k gave no keypoint.
    pub no_keypoints2: bool,
    /// Fewer than 4 cross-checked matches (or RANSAC failed): no homography estimate.
    pub no_homography: bool,
    /// No point repeated: MLE undefined for this pair.
    pub nothing_repeated: bool,
}

impl PairFlags {
    /// True when any flag is set.
    pub fn any(&self) -> bool {
        self.no_keypoints1 || self.no_keypoints2 || self.no_homography || self.nothing_repeated
    }
}

/// Everything measured on one pair.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PairResult {
    /// Sequence name.
    pub sequence: String,
    /// Alteration of the sequence.
    pub kind: SequenceKind,
    /// Index of the second image (2..6).
    pub k: usize,
    /// Keypoints of image 1 and image k.
    pub n1: usize,
    /// Keypoints of image k.
    pub n2: usize,
    /// Cross-checked brute-force matches.
    pub matches: usize,
    /// Correct matches (RANSAC inliers or ground truth, by protocol).
    pub correct_matches: usize,
    /// Mean corner error of the estimated homography, `None` without an estimate.
    pub corner_error: Option<f64>,
    /// Correctness at each of [`CORNER_THRESHOLDS`].
    pub correct: [bool; CORNER_THRESHOLDS.len()],
    /// Repeatability.
    pub repeatability: f64,
    /// Localisation error (`None` when nothing is repeated).
    pub mle: Option<f64>,
    /// Average precision of the mutual-NN matches.
    pub nn_map: f64,
    /// Matching score.
    pub matching_score: f64,
    /// Flags.
    pub flags: PairFlags,
    /// Time of the metrics of this pair, milliseconds.
    pub metric_ms: f64,
}

/// Means over a set of pairs, with the JSON keys of the issue.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Number of pairs.
    pub pairs: usize,
    /// Fraction of pairs with corner error ≤ 1 px.
    pub h_eps1: f64,
    /// ≤ 3 px.
    pub h_eps3: f64,
    /// ≤ 5 px.
    pub h_eps5: f64,
    /// ≤ 10 px.
    pub h_eps10: f64,
    /// ≤ 20 px.
    pub h_eps20: f64,
    /// ≤ 50 px.
    pub h_eps50: f64,
    /// Mean repeatability.
    pub repeatability: f64,
    /// Mean localisation error over the pairs where something is repeated (`null` if none).
    pub mle: Option<f64>,
    /// Mean NN mAP.
    pub nn_map: f64,
    /// Mean matching score.
    pub matching_score: f64,
    /// Pairs with a flag set.
    pub flagged_pairs: usize,
    /// Pairs that entered the MLE mean.
    pub mle_pairs: usize,
    /// Pairs where an image had no keypoint.
    pub no_keypoint_pairs: usize,
    /// Pairs without a homography estimate (fewer than 4 matches or RANSAC failure).
    pub no_homography_pairs: usize,
}

impl Summary {
    /// Means over `pairs` (all zeros for an empty set).
    pub fn from_pairs<'a>(pairs: impl IntoIterator<Item = &'a PairResult>) -> Self {
        let pairs: Vec<&PairResult> = pairs.into_iter().collect();
        let n = pairs.len();
        let mean = |f: &dyn Fn(&PairResult) -> f64| {
            if n == 0 {
                0.0
            } else {
                pairs.iter().map(|p| f(p)).sum::<f64>() / n as f64
            }
        };
        let eps = |i: usize| mean(&|p: &PairResult| f64::from(u8::from(p.correct[i])));
        let mles: Vec<f64> = pairs.iter().filter_map(|p| p.mle).collect();
        Self {
            pairs: n,
            h_eps1: eps(0),
            h_eps3: eps(1),
            h_eps5: eps(2),
            h_eps10: eps(3),
            h_eps20: eps(4),
            h_eps50: eps(5),
            repeatability: mean(&|p: &PairResult| p.repeatability),
            mle: (!mles.is_empty()).then(|| mles.iter().sum::<f64>() / mles.len() as f64),
            nn_map: mean(&|p: &PairResult| p.nn_map),
            matching_score: mean(&|p: &PairResult| p.matching_score),
            flagged_pairs: pairs.iter().filter(|p| p.flags.any()).count(),
            mle_pairs: mles.len(),
            no_keypoint_pairs: pairs
                .iter()
                .filter(|p| p.flags.no_keypoints1 || p.flags.no_keypoints2)
                .count(),
            no_homography_pairs: pairs.iter().filter(|p| p.flags.no_homography).count(),
        }
    }
}

/// Timing of a run.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Timing {
    /// Mean extraction time per image (network + post-processing), milliseconds.
    pub extract_ms_per_image: f64,
    /// Mean metric time per pair (matching, RANSAC, repeatability, mAP), milliseconds.
    pub metric_ms_per_pair: f64,
    /// Wall-clock time of the whole run divided by the number of pairs (loading, preprocessing,
    /// extraction and metrics, the metrics of a sequence's pairs in parallel), milliseconds.
    pub wall_ms_per_pair: f64,
}

/// The result of an evaluation run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Report {
    /// The options used.
    pub config: EvalConfig,
    /// Every pair, in sequence then k order.
    pub pairs: Vec<PairResult>,
    /// Means over all pairs.
    pub summary: Summary,
    /// Timing.
    pub timing: Timing,
}

impl Report {
    /// Summaries per sequence, in order.
    pub fn per_sequence(&self) -> Vec<(String, Summary)> {
        let mut names: Vec<&str> = Vec::new();
        for p in &self.pairs {
            if names.last() != Some(&p.sequence.as_str()) {
                names.push(&p.sequence);
            }
        }
        names
            .into_iter()
            .map(|n| {
                (
                    n.to_string(),
                    Summary::from_pairs(self.pairs.iter().filter(|p| p.sequence == n)),
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(seq: &str, k: usize, correct: [bool; 6], rep: f64, mle: Option<f64>) -> PairResult {
        PairResult {
            sequence: seq.into(),
            kind: SequenceKind::Viewpoint,
            k,
            n1: 10,
            n2: 10,
            matches: 5,
            correct_matches: 4,
            corner_error: Some(2.0),
            correct,
            repeatability: rep,
            mle,
            nn_map: 0.5,
            matching_score: 0.4,
            flags: PairFlags {
                nothing_repeated: mle.is_none(),
                ..PairFlags::default()
            },
            metric_ms: 1.0,
        }
    }

    #[test]
    fn summary_means_and_mle_over_repeated_pairs() {
        let t = [false, true, true, true, true, true];
        let f = [false; 6];
        let pairs = vec![
            pair("a", 2, t, 0.6, Some(1.0)),
            pair("a", 3, f, 0.2, None),
            pair("b", 2, t, 0.4, Some(2.0)),
        ];
        let s = Summary::from_pairs(&pairs);
        assert_eq!(s.pairs, 3);
        assert!((s.h_eps3 - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.h_eps1, 0.0);
        assert!((s.repeatability - 0.4).abs() < 1e-12);
        assert_eq!(s.mle, Some(1.5));
        assert_eq!((s.mle_pairs, s.flagged_pairs), (2, 1));
        let e = Summary::from_pairs(&[]);
        assert_eq!((e.pairs, e.mle, e.h_eps3), (0, None, 0.0));
        let json = serde_json::to_value(&s).unwrap();
        for key in [
            "pairs",
            "h_eps1",
            "h_eps3",
            "h_eps5",
            "h_eps10",
            "repeatability",
            "mle",
            "nn_map",
            "matching_score",
        ] {
            assert!(json.get(key).is_some(), "missing {key}");
        }
        let r = Report {
            config: EvalConfig::default(),
            pairs,
            summary: s,
            timing: Timing::default(),
        };
        let per = r.per_sequence();
        assert_eq!(per.len(), 2);
        assert_eq!((per[0].0.as_str(), per[0].1.pairs), ("a", 2));
    }

    #[test]
    fn options_parse() {
        assert_eq!(Protocol::parse("gt").unwrap(), Protocol::Gt);
        assert!(Protocol::parse("x").is_err());
        assert_eq!(Resize::parse("240x320").unwrap(), PAPER_SIZE);
        assert_eq!(Resize::parse("none").unwrap(), Resize::None);
        assert!(Resize::parse("240").is_err());
        assert!(Resize::parse("2x3").is_err());
    }
}
