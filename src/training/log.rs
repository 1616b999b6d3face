//! The training log: `log.csv`, one row per step and per validation, appended as they come and
//! cut back to the checkpoint on resume; `curves.png` is drawn from it.
use std::io::Write;
use std::path::{Path, PathBuf};

use super::DepthStats;
use crate::{Error, Result};

/// The per-step CSV log. Rows are appended and flushed as they come; a resumed run first
/// rewrites the file (atomically) without the rows after its checkpoint.
pub(super) struct CsvLog {
    path: PathBuf,
    file: std::fs::File,
}

fn csv_header(stages: usize) -> String {
    let mut h = String::from("step,phase,lr,loss");
    for k in 1..=stages {
        h += &format!(",stage{k}_l1,stage{k}_less1,stage{k}_less3");
    }
    h + ",auroc,seconds,samples_skipped"
}

impl CsvLog {
    /// Opens `path` for appending, keeping rows with step <= `keep_until` (None = start afresh).
    pub(super) fn open(
        path: &Path,
        stages: usize,
        keep_until: Option<usize>,
    ) -> Result<(Self, Vec<LogRow>)> {
        let header = csv_header(stages);
        let mut rows = Vec::new();
        let mut text = header.clone() + "\n";
        if let Some(until) = keep_until {
            if let Ok(old) = std::fs::read_to_string(path) {
                for line in old.lines().skip(1) {
                    // A line cut by a kill has too few fields: parse() leaves it out.
                    if let Some(row) = LogRow::parse(line, stages) {
                        if row.step <= until {
                            text += line;
                            text += "\n";
                            rows.push(row);
                        }
                    }
                }
            }
        }
        crate::io::atomic_write(path, |w| w.write_all(text.as_bytes()))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        Ok((
            CsvLog {
                path: path.to_path_buf(),
                file,
            },
            rows,
        ))
    }

    pub(super) fn append(&mut self, row: &LogRow) -> Result<()> {
        let line = row.format() + "\n";
        self.file
            .write_all(line.as_bytes())
            .map_err(|e| Error::io(&self.path, e))
    }
}

/// What a row of the log records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// A training step that updated the weights.
    Train,
    /// A training step with a non-finite loss: no update.
    Skipped,
    /// A validation.
    Val,
}

impl Phase {
    /// The name in the CSV's `phase` column.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Skipped => "skipped",
            Phase::Val => "val",
        }
    }

    /// The phase named `s` in the CSV.
    pub fn parse(s: &str) -> Option<Phase> {
        [Phase::Train, Phase::Skipped, Phase::Val]
            .into_iter()
            .find(|p| p.as_str() == s)
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One CSV row: a training step or a validation.
#[derive(Debug, Clone, PartialEq)]
pub struct LogRow {
    /// Steps done.
    pub step: usize,
    /// What the row records.
    pub phase: Phase,
    /// The step's learning rate.
    pub lr: f64,
    /// The training loss (NaN for a validation).
    pub loss: f64,
    /// Per stage, coarse to fine: the batch's (training) or the validation's metrics.
    pub stages: Vec<DepthStats>,
    /// The validation's occlusion AUROC.
    pub auroc: Option<f64>,
    /// Wall time of the step (0 for a validation).
    pub seconds: f64,
    /// Training samples left out by the loader so far (all sessions).
    pub samples_skipped: usize,
}

impl LogRow {
    /// The CSV line (no newline).
    pub fn format(&self) -> String {
        let mut s = format!("{},{},{:e},{}", self.step, self.phase, self.lr, self.loss);
        for st in &self.stages {
            s += &format!(",{},{},{}", st.l1, st.less1, st.less3);
        }
        s += &match self.auroc {
            Some(a) => format!(",{a}"),
            None => ",".into(),
        };
        s + &format!(",{:.3},{}", self.seconds, self.samples_skipped)
    }

    /// A row of this format, or of the one before `samples_skipped` (read as 0).
    pub fn parse(line: &str, stages: usize) -> Option<LogRow> {
        let f: Vec<&str> = line.split(',').collect();
        let base = 6 + 3 * stages;
        let samples_skipped = match f.len() {
            n if n == base => 0,
            n if n == base + 1 => f[base].parse().ok()?,
            _ => return None,
        };
        let num = |s: &str| s.parse::<f64>().ok();
        let stats = (0..stages)
            .map(|k| {
                Some(DepthStats {
                    l1: num(f[4 + 3 * k])?,
                    less1: num(f[5 + 3 * k])?,
                    less3: num(f[6 + 3 * k])?,
                })
            })
            .collect::<Option<Vec<_>>>()?;
        Some(LogRow {
            step: f[0].parse().ok()?,
            phase: Phase::parse(f[1])?,
            lr: num(f[2])?,
            loss: num(f[3])?,
            stages: stats,
            auroc: num(f[4 + 3 * stages]),
            seconds: num(f[5 + 3 * stages])?,
            samples_skipped,
        })
    }
}

/// Redraws `<run_dir>/curves.png` from `<run_dir>/log.csv` (a run with `stages` stages).
pub fn plot_log(run_dir: &Path, stages: usize) -> Result<PathBuf> {
    let csv = run_dir.join("log.csv");
    let text = crate::io::read_text(&csv)?;
    let rows: Vec<LogRow> = text
        .lines()
        .skip(1)
        .filter_map(|l| LogRow::parse(l, stages))
        .collect();
    let out = run_dir.join("curves.png");
    crate::viz::plot_training_curves(&out, &rows)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_rows_round_trip() {
        let row = LogRow {
            step: 12,
            phase: Phase::Val,
            lr: 5e-4,
            loss: f64::NAN,
            stages: vec![
                DepthStats {
                    l1: 1.5,
                    less1: 0.25,
                    less3: 0.75
                };
                3
            ],
            auroc: Some(0.8),
            seconds: 0.0,
            samples_skipped: 4,
        };
        let line = row.format();
        assert!(line.starts_with("12,val,"), "{line}");
        let back = LogRow::parse(&line, 3).unwrap();
        assert_eq!(back.step, 12);
        assert_eq!(back.phase, Phase::Val);
        assert_eq!(back.stages, row.stages);
        assert_eq!(back.auroc, Some(0.8));
        assert_eq!(back.samples_skipped, 4);
        assert_eq!(line.split(',').count(), csv_header(3).split(',').count());
        // A log written before the samples_skipped column still resumes.
        let old = line.rsplit_once(',').unwrap().0;
        assert_eq!(LogRow::parse(old, 3).unwrap().samples_skipped, 0);
        assert!(LogRow::parse("12,train,1e-3", 3).is_none());
        for p in [Phase::Train, Phase::Skipped, Phase::Val] {
            assert_eq!(Phase::parse(&p.to_string()), Some(p));
        }
    }
}
