//! Repeated-run comparison, as in the Semantic SuperPoint paper's Table II: each run's
//! statistic (default: mean APE translation after Sim3 Umeyama alignment), then per group the
//! mean ± population std (ddof = 0) of the run statistics, and the Kruskal–Wallis p-value
//! between the groups ([`crate::kruskal`]).

use crate::input::{pair_with, GroundTruth, LoadOptions};
use crate::kruskal::{kruskal_wallis, KruskalWallis};
use crate::metrics::{ape, rpe, PoseErrors, Relation, RpeOptions};
use crate::stats::mean_std;
use crate::{EvalError, Result};
use ssp_geometry::AlignmentKind;
use std::path::{Path, PathBuf};

/// Which metric each run is reduced to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunMetric {
    /// Absolute pose error.
    Ape,
    /// Relative pose error (δ = 1 frame, consecutive pairs).
    Rpe,
}

/// Which statistic of a run's errors is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunStat {
    /// Mean error (the paper's choice).
    Mean,
    /// Root mean square error.
    Rmse,
}

impl std::str::FromStr for RunMetric {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "ape" => Ok(Self::Ape),
            "rpe" => Ok(Self::Rpe),
            o => Err(format!("unknown metric '{o}' (ape, rpe)")),
        }
    }
}

impl std::str::FromStr for RunStat {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "mean" => Ok(Self::Mean),
            "rmse" => Ok(Self::Rmse),
            o => Err(format!("unknown statistic '{o}' (mean, rmse)")),
        }
    }
}

/// Options of a comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompareOptions {
    /// APE or RPE.
    pub metric: RunMetric,
    /// Alignment of each run (the paper: Sim3).
    pub align: AlignmentKind,
    /// Statistic per run.
    pub stat: RunStat,
    /// Relation (translation by default).
    pub relation: Relation,
}

impl Default for CompareOptions {
    fn default() -> Self {
        Self {
            metric: RunMetric::Ape,
            align: AlignmentKind::Sim3,
            stat: RunStat::Mean,
            relation: Relation::Trans,
        }
    }
}

/// One group's result.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupResult {
    /// Group name.
    pub name: String,
    /// The run files, in the order evaluated.
    pub files: Vec<PathBuf>,
    /// The per-run statistic.
    pub runs: Vec<f64>,
    /// Mean of `runs`.
    pub mean: f64,
    /// Population std of `runs`.
    pub std: f64,
}

/// The comparison of all groups.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// Per group.
    pub groups: Vec<GroupResult>,
    /// Kruskal–Wallis test between the groups (None with a single group).
    pub test: Option<KruskalWallis>,
}

/// The full error vector of one run.
pub fn run_errors(
    gt: &GroundTruth,
    est: &Path,
    load: &LoadOptions,
    opts: &CompareOptions,
) -> Result<PoseErrors> {
    let paired = pair_with(gt, est, load)?;
    match opts.metric {
        RunMetric::Ape => ape(
            &paired.reference,
            &paired.estimate,
            opts.align,
            opts.relation,
        ),
        RunMetric::Rpe => rpe(
            &paired.reference,
            &paired.estimate,
            &RpeOptions {
                relation: opts.relation,
                align: opts.align,
                ..RpeOptions::default()
            },
        ),
    }
}

/// The statistic of one run; errors name the run file.
pub fn run_statistic(
    gt: &GroundTruth,
    est: &Path,
    load: &LoadOptions,
    opts: &CompareOptions,
) -> Result<f64> {
    let r = run_errors(gt, est, load, opts).map_err(|e| EvalError::InFile {
        path: est.to_path_buf(),
        inner: Box::new(e),
    })?;
    Ok(match opts.stat {
        RunStat::Mean => r.stats.mean,
        RunStat::Rmse => r.stats.rmse,
    })
}

/// Evaluates every run of every group and tests the groups against each other.
pub fn compare(
    gt: &GroundTruth,
    groups: &[(String, Vec<PathBuf>)],
    load: &LoadOptions,
    opts: &CompareOptions,
) -> Result<Comparison> {
    if groups.is_empty() {
        return Err(EvalError::Invalid("no groups to compare".into()));
    }
    let mut out = Vec::with_capacity(groups.len());
    for (name, files) in groups {
        if files.is_empty() {
            return Err(EvalError::Invalid(format!(
                "group '{name}' has no trajectory files"
            )));
        }
        let runs = files
            .iter()
            .map(|f| run_statistic(gt, f, load, opts))
            .collect::<Result<Vec<f64>>>()?;
        let (mean, std) = mean_std(&runs)?;
        out.push(GroupResult {
            name: name.clone(),
            files: files.clone(),
            runs,
            mean,
            std,
        });
    }
    let test = if out.len() >= 2 {
        let refs: Vec<&[f64]> = out.iter().map(|g| g.runs.as_slice()).collect();
        Some(kruskal_wallis(&refs)?)
    } else {
        None
    };
    Ok(Comparison { groups: out, test })
}
