//! The trajectory-evaluation steps the commands share: the repeated-run comparison of
//! `ssp eval compare`, the demo's Table II and the experiments' tables (per-run APE/RPE
//! statistic, per-group mean ± population std, Kruskal–Wallis p; [`ssp_eval::compare`]), with
//! run files given as globs, and the APE/RPE of one run against its ground truth.

use std::path::{Path, PathBuf};

use serde_json::json;
use ssp_eval::compare::{compare, CompareOptions, Comparison, RunMetric, RunStat};
use ssp_eval::input::{load_ground_truth, load_pair, LoadOptions, Paired};
use ssp_eval::metrics::{PoseErrors, Relation, RpeOptions};
use ssp_eval::{ape, plot, rpe, AlignmentKind};

use crate::{bail, Context, Result};

/// Sort key that orders `2.txt` before `10.txt` (runs are usually numbered).
pub fn natural_key(p: &Path) -> Vec<(String, u64)> {
    let s = p.to_string_lossy();
    let mut out = Vec::new();
    let mut text = String::new();
    let mut num: Option<u64> = None;
    for ch in s.chars() {
        if let Some(d) = ch.to_digit(10) {
            num = Some(
                num.unwrap_or(0)
                    .saturating_mul(10)
                    .saturating_add(u64::from(d)),
            );
        } else {
            if let Some(n) = num.take() {
                out.push((std::mem::take(&mut text), n));
            }
            text.push(ch);
        }
    }
    out.push((text, num.unwrap_or(0)));
    out
}

/// The files a group's glob matches, in natural order; an error naming the group when the
/// pattern is invalid or matches nothing.
pub fn expand_glob(name: &str, pattern: &str) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = glob::glob(pattern)
        .with_context(|| format!("group '{name}': invalid glob '{pattern}'"))?
        .collect::<std::result::Result<Vec<_>, _>>()
        .with_context(|| format!("group '{name}': reading '{pattern}'"))?;
    files.retain(|f| f.is_file());
    if files.is_empty() {
        bail!("group '{name}': the glob '{pattern}' matches no files");
    }
    files.sort_by_cached_key(|f| natural_key(f));
    Ok(files)
}

/// Compares groups of runs given as `(name, glob)` against the ground truth `gt`.
pub fn compare_globs(
    gt: &Path,
    groups: &[(String, String)],
    load: &LoadOptions,
    opts: &CompareOptions,
) -> Result<Comparison> {
    let truth = load_ground_truth(gt, load)
        .with_context(|| format!("reading ground truth {}", gt.display()))?;
    let mut expanded: Vec<(String, Vec<PathBuf>)> = Vec::with_capacity(groups.len());
    for (name, pattern) in groups {
        if expanded.iter().any(|(n, _)| n == name) {
            bail!("group '{name}' is given twice");
        }
        expanded.push((name.clone(), expand_glob(name, pattern)?));
    }
    Ok(compare(&truth, &expanded, load, opts)?)
}

/// `APE` / `RPE`.
pub fn metric_name(m: RunMetric) -> &'static str {
    match m {
        RunMetric::Ape => "APE",
        RunMetric::Rpe => "RPE",
    }
}

/// `mean` / `rmse`.
pub fn stat_name(s: RunStat) -> &'static str {
    match s {
        RunStat::Mean => "mean",
        RunStat::Rmse => "rmse",
    }
}

/// The relation's name in tables.
pub fn relation_name(r: Relation) -> &'static str {
    match r {
        Relation::Trans => "translation [m]",
        Relation::AngleDeg => "rotation angle [deg]",
        Relation::Rot => "‖R−I‖_F",
        Relation::Full => "‖E−I‖_F",
    }
}

/// One JSON object, one entry per group in the order given (built by hand: serde_json's map
/// sorts keys): `{"NAME": {"runs", "mean", "std", "p_value"}, ...}`.
pub fn comparison_json(c: &Comparison) -> String {
    let p_value = c.test.map(|t| t.p_value);
    let entries: Vec<String> = c
        .groups
        .iter()
        .map(|g| {
            let v = json!({ "runs": g.runs, "mean": g.mean, "std": g.std, "p_value": p_value });
            format!("{}:{}", serde_json::Value::String(g.name.clone()), v)
        })
        .collect();
    format!("{{{}}}", entries.join(","))
}

/// The comparison as a text table.
pub fn comparison_text(c: &Comparison, opts: &CompareOptions) -> String {
    let mut t = format!(
        "{} {} of each run ({:?} alignment, {}), mean ± population std over runs\n",
        metric_name(opts.metric),
        stat_name(opts.stat),
        opts.align,
        relation_name(opts.relation)
    );
    t.push_str(&format!(
        "  {:<10} {:>5} {:>12} {:>12}\n",
        "group", "runs", "mean", "std"
    ));
    for g in &c.groups {
        t.push_str(&format!(
            "  {:<10} {:>5} {:>12.6} {:>12.6}\n",
            g.name,
            g.runs.len(),
            g.mean,
            g.std
        ));
    }
    match c.test {
        Some(k) => t.push_str(&format!(
            "  Kruskal-Wallis H = {:.6} (dof {}), p = {:.6e}\n",
            k.h, k.dof, k.p_value
        )),
        None => t.push_str("  (one group: no test)\n"),
    }
    t
}

/// Box plot of the per-run statistic of each group (PNG or SVG by extension).
pub fn plot_comparison(path: &Path, c: &Comparison, opts: &CompareOptions) -> Result<()> {
    let data: Vec<(String, Vec<f64>)> = c
        .groups
        .iter()
        .map(|g| (g.name.clone(), g.runs.clone()))
        .collect();
    let (metric, stat) = (metric_name(opts.metric), stat_name(opts.stat));
    let title = match c.test.map(|t| t.p_value) {
        Some(p) => format!(
            "per-run {metric} {stat} ({:?} aligned), Kruskal-Wallis p = {p:.3e}",
            opts.align
        ),
        None => format!("per-run {metric} {stat} ({:?} aligned)", opts.align),
    };
    let y = format!("{metric} {stat} [{}]", opts.relation.unit());
    plot::plot_box(path, &data, &y, &title)?;
    Ok(())
}

/// The APE and RPE (δ = 1 frame, translation) of one run's trajectory against its ground
/// truth, both after `align`, and the ground-truth path length (m).
pub struct RunErrors {
    /// Absolute pose error.
    pub ape: PoseErrors,
    /// Relative pose error.
    pub rpe: PoseErrors,
    /// Length of the ground-truth path (m).
    pub path_length_m: f64,
    /// The paired poses the errors were computed on.
    pub paired: Paired,
}

/// [`RunErrors`] of `trajectory` (format detected) against `gt_poses`.
pub fn run_errors(gt_poses: &Path, trajectory: &Path, align: AlignmentKind) -> Result<RunErrors> {
    let paired = load_pair(gt_poses, trajectory, &LoadOptions::default()).with_context(|| {
        format!(
            "pairing {} with {}",
            trajectory.display(),
            gt_poses.display()
        )
    })?;
    let ape = ape(&paired.reference, &paired.estimate, align, Relation::Trans)?;
    let rpe = rpe(
        &paired.reference,
        &paired.estimate,
        &RpeOptions {
            align,
            ..RpeOptions::default()
        },
    )?;
    let path_length_m: f64 = paired
        .reference
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum();
    Ok(RunErrors {
        ape,
        rpe,
        path_length_m,
        paired,
    })
}

/// The title of an APE/RPE figure: `KIND FILE (ALIGN alignment): rmse R, mean M UNIT`, as
/// `ssp eval ape|rpe --plot` and the demo write it.
pub fn error_plot_title(
    kind: &str,
    estimate: &Path,
    align: AlignmentKind,
    relation: Relation,
    e: &PoseErrors,
) -> String {
    let name = estimate
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "{kind} {name} ({align:?} alignment): rmse {:.4}, mean {:.4} {}",
        e.stats.rmse,
        e.stats.mean,
        relation.unit()
    )
}

/// Writes the APE figure of a run (top view coloured by error, error over time) to `path`
/// (`.png` or `.svg`), titled by [`error_plot_title`].
pub fn plot_run_ape(
    path: &Path,
    trajectory: &Path,
    e: &RunErrors,
    align: AlignmentKind,
) -> Result<()> {
    let title = error_plot_title("APE", trajectory, align, Relation::Trans, &e.ape);
    plot::plot_ape(
        path,
        &e.paired.reference,
        &e.ape,
        e.paired.timestamps.as_deref(),
        &title,
        Relation::Trans.unit(),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_puts_2_before_10() {
        let mut v = [PathBuf::from("r/10.txt"), PathBuf::from("r/2.txt")];
        v.sort_by_cached_key(|p| natural_key(p));
        assert_eq!(v[0], PathBuf::from("r/2.txt"));
    }

    #[test]
    fn an_empty_glob_names_its_group() {
        let e = expand_glob("orb", "/nonexistent/*.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("'orb'") && e.contains("matches no files"), "{e}");
    }
}
