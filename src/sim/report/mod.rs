//! The experiment report: `summary.json`, `report.md` and the plots of `mantra demo`.
//!
//! [`write_outputs`] writes all three kinds of file. The parts:
//! * [`claims`]: each of the paper's claims against our numbers, with a verdict by a threshold
//!   stated in [`thresholds`] (and repeated in the report's text). Nothing there hard-codes a
//!   verdict: change a number and the verdict follows. The rules live apart from the rendering.
//! * [`render`](mod@render): the compact fixed-width table printed at the end of `mantra demo`
//!   ([`summary_table`]) and the text of `report.md`.
//! * `format`: how numbers and tables are written.

mod claims;
mod format;
mod render;
#[cfg(test)]
mod tests;

pub use claims::{
    Claim, SweepShape, Verdict, discussion, guard_bound, paper, sweep_shape, thresholds,
    track_limit,
};
pub use render::summary_table;

use super::plots::{self, PlotError};
use super::summary::ReportInput;
use std::fmt;
use std::io;
use std::path::{Path, PathBuf};

/// An error writing the report, naming the file concerned.
#[derive(Debug)]
pub enum ReportError {
    /// A file or the directory could not be created or written.
    Io { path: PathBuf, source: io::Error },
    /// The summary holds a non-finite number (it would not survive JSON).
    NonFinite { path: PathBuf, field: String },
    /// `summary.json` could not be serialized.
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// A plot could not be drawn.
    Plot(PlotError),
}

impl fmt::Display for ReportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReportError::Io { path, source } => write!(f, "writing {}: {source}", path.display()),
            ReportError::NonFinite { path, field } => write!(
                f,
                "writing {}: summary field {field}; every number must be finite",
                path.display()
            ),
            ReportError::Json { path, source } => {
                write!(f, "writing {}: {source}", path.display())
            }
            ReportError::Plot(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for ReportError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ReportError::Io { source, .. } => Some(source),
            ReportError::Json { source, .. } => Some(source),
            ReportError::Plot(e) => Some(e),
            ReportError::NonFinite { .. } => None,
        }
    }
}

pub const SUMMARY_JSON: &str = "summary.json";
pub const REPORT_MD: &str = "report.md";

/// Writes `summary.json` (pretty), the plots the input has data for, and `report.md` into
/// `dir` (created if missing). Returns the paths written, `summary.json` first.
pub fn write_outputs(dir: &Path, input: &ReportInput) -> Result<Vec<PathBuf>, ReportError> {
    let json_path = dir.join(SUMMARY_JSON);
    input
        .summary
        .check_finite()
        .map_err(|field| ReportError::NonFinite {
            path: json_path.clone(),
            field,
        })?;
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut json =
        serde_json::to_string_pretty(&input.summary).map_err(|source| ReportError::Json {
            path: json_path.clone(),
            source,
        })?;
    json.push('\n');
    write_file(&json_path, &json)?;

    let rendered = plots::render_all(dir, input).map_err(ReportError::Plot)?;
    let md_path = dir.join(REPORT_MD);
    write_file(
        &md_path,
        &render::report_markdown(&input.summary, &rendered),
    )?;

    let mut paths = vec![json_path];
    paths.extend(rendered.into_iter().map(|r| r.path));
    paths.push(md_path);
    Ok(paths)
}

fn write_file(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::write(path, text).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}
