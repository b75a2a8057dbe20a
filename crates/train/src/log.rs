//! Training logs: a CSV file (one row per logged step, header = column names) that survives
//! resumption (rows after the checkpointed step are dropped on resume, so the log always matches
//! the weights), and PNG plots of every column against the step.

use std::io::Write;
use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::error::{io_err, Result, TrainError};

/// Plot size (pixels).
const PLOT_SIZE: (u32, u32) = (900, 500);

/// An append-only CSV log.
#[derive(Debug)]
pub struct CsvLog {
    path: PathBuf,
    columns: Vec<String>,
}

/// Copies `path` to the first free `<name>.<n>.old` beside it.
fn keep_aside(path: &Path) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let aside = (1..)
        .map(|n| path.with_file_name(format!("{name}.{n}.old")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| path.with_extension("old"));
    std::fs::copy(path, &aside).map_err(io_err(&aside))?;
    tracing::warn!(
        "{}: written with other columns; the old log is kept as {}",
        path.display(),
        aside.display()
    );
    Ok(())
}

impl CsvLog {
    /// Opens `path` with `columns` (first column `step`). Fresh runs truncate the file; resumed
    /// runs keep the rows with `step ≤ keep_until`. A resumed log written with other columns (an
    /// older version of the loop) is carried over by column name, empty where a column is new;
    /// when that would drop one of its columns, the old file is first kept beside it as
    /// `<name>.<n>.old` (warned), so no logged value is lost.
    pub fn open(path: &Path, columns: &[&str], keep_until: Option<u64>) -> Result<Self> {
        let columns: Vec<String> = columns.iter().map(|s| (*s).to_string()).collect();
        let header = columns.join(",");
        let mut text = format!("{header}\n");
        if let Some(limit) = keep_until {
            if let Ok(old) = std::fs::read_to_string(path) {
                let mut lines = old.lines();
                let old_header = lines.next().unwrap_or_default();
                let old_cols: Vec<&str> = old_header.split(',').collect();
                // Position in the old row of each new column.
                let from: Vec<Option<usize>> = columns
                    .iter()
                    .map(|c| old_cols.iter().position(|o| o == c))
                    .collect();
                if old_header != header && old_cols.iter().any(|o| !columns.iter().any(|c| c == o))
                {
                    keep_aside(path)?;
                }
                for l in lines {
                    let cells: Vec<&str> = l.split(',').collect();
                    let step = cells.first().and_then(|s| s.parse::<u64>().ok());
                    if step.is_none_or(|s| s > limit) {
                        continue;
                    }
                    if old_header == header {
                        text.push_str(l);
                    } else {
                        let row: Vec<&str> = from
                            .iter()
                            .map(|i| i.and_then(|i| cells.get(i).copied()).unwrap_or(""))
                            .collect();
                        text.push_str(&row.join(","));
                    }
                    text.push('\n');
                }
            }
        }
        std::fs::write(path, text).map_err(io_err(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            columns,
        })
    }

    /// Appends a row (values in column order).
    pub fn row(&mut self, values: &[f64]) -> Result<()> {
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(io_err(&self.path))?;
        let line: Vec<String> = values
            .iter()
            .map(|v| {
                if v.is_nan() {
                    String::new()
                } else {
                    format!("{v}")
                }
            })
            .collect();
        writeln!(f, "{}", line.join(",")).map_err(io_err(&self.path))
    }

    /// The column names.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads a CSV log: column names and rows (empty cells as NaN).
pub fn read_csv(path: &Path) -> Result<(Vec<String>, Vec<Vec<f64>>)> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut lines = text.lines();
    let cols: Vec<String> = lines
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::to_string)
        .collect();
    let mut rows = Vec::new();
    for (i, l) in lines.enumerate() {
        let r: Vec<f64> = l
            .split(',')
            .map(|c| {
                if c.is_empty() {
                    Ok(f64::NAN)
                } else {
                    c.parse::<f64>()
                }
            })
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| TrainError::LabelFile {
                path: path.to_path_buf(),
                line: i + 2,
                text: l.to_string(),
                reason: e.to_string(),
            })?;
        rows.push(r);
    }
    Ok((cols, rows))
}

/// Plots each column `c` of the log (except `step`) against the step into `DIR/c.png`.
pub fn plot_log(csv: &Path, dir: &Path, columns: &[&str]) -> Result<Vec<PathBuf>> {
    let (cols, rows) = read_csv(csv)?;
    let mut out = Vec::new();
    for name in columns {
        let Some(ci) = cols.iter().position(|c| c == name) else {
            continue;
        };
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| Some((*r.first()?, *r.get(ci)?)))
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        if pts.len() < 2 {
            continue;
        }
        let path = dir.join(format!("{name}.png"));
        plot_series(&path, name, &pts).map_err(|e| TrainError::Image {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        out.push(path);
    }
    Ok(out)
}

fn plot_series(
    path: &Path,
    name: &str,
    pts: &[(f64, f64)],
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let (x0, x1) = (pts[0].0, pts[pts.len() - 1].0.max(pts[0].0 + 1.0));
    let lo = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.05).max(1e-9);
    let mut chart = ChartBuilder::on(&root)
        .caption(name, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))?;
    chart.configure_mesh().x_desc("step").y_desc(name).draw()?;
    chart.draw_series(LineSeries::new(pts.iter().copied(), &BLUE))?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resumed_logs_keep_their_rows_by_column_name_and_never_lose_values() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("log.csv");
        let mut log = CsvLog::open(&p, &["step", "a", "b"], None).unwrap();
        for s in 1..=3 {
            log.row(&[s as f64, 10.0 * s as f64, f64::NAN]).unwrap();
        }
        // Same columns: rows after the checkpoint (step 2) are dropped.
        CsvLog::open(&p, &["step", "a", "b"], Some(2)).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "step,a,b\n1,10,\n2,20,\n"
        );
        // A new column: the old values follow their names, the new column is empty.
        CsvLog::open(&p, &["step", "a", "b", "c"], Some(2)).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "step,a,b,c\n1,10,,\n2,20,,\n"
        );
        assert!(!dir.path().join("log.csv.1.old").exists());
        // A column gone: the old file is kept aside first.
        CsvLog::open(&p, &["step", "c"], Some(2)).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "step,c\n1,\n2,\n");
        assert_eq!(
            std::fs::read_to_string(dir.path().join("log.csv.1.old")).unwrap(),
            "step,a,b,c\n1,10,,\n2,20,,\n"
        );
    }
}
