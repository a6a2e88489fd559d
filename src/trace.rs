//! Event traces: which points had an event in which mission, as a CSV file.
//!
//! Format (documented in the README): `#` lines are comments; the first other line is a header
//! `mission,<id>,<id>,…` naming the points of interest in route order; then one row per mission,
//! `<mission>,<0|1>,<0|1>,…`, missions numbered from 1 and consecutive. Replaying a trace gives every
//! decision method exactly the same events.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Events per mission and point.
#[derive(Debug, Clone, PartialEq)]
pub struct EventTrace {
    /// Point ids, in route order.
    pub points: Vec<String>,
    /// `missions[k][i]`: an event at point `i` in mission `k + 1`.
    pub missions: Vec<Vec<bool>>,
}

/// A trace file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: line {line}: {problem}")]
    Invalid { file: PathBuf, line: usize, problem: String },
}

impl EventTrace {
    /// Reads a trace file.
    pub fn load(path: &Path) -> Result<Self, TraceError> {
        let text = crate::files::read_text(path, crate::files::limit::TRACE)
            .map_err(|source| TraceError::Io { file: path.into(), source })?;
        Self::parse(&text).map_err(|(line, problem)| TraceError::Invalid { file: path.into(), line, problem })
    }

    /// Parses trace text; `Err` is `(line number, problem)`.
    pub fn parse(text: &str) -> Result<Self, (usize, String)> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(n, l)| (n + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let (hline, header) = lines.next().ok_or((1, "empty trace: no header line".to_string()))?;
        let mut cols = header.split(',').map(str::trim);
        if cols.next() != Some("mission") {
            return Err((hline, "the header must start with \"mission\"".into()));
        }
        let points: Vec<String> = cols.map(String::from).collect();
        if points.is_empty() || points.iter().any(String::is_empty) {
            return Err((hline, "the header must name every point of interest".into()));
        }
        let mut missions = Vec::new();
        for (n, line) in lines {
            let mut cells = line.split(',').map(str::trim);
            let expected = missions.len() + 1;
            let index = cells.next().unwrap_or_default();
            if index.parse::<usize>().ok() != Some(expected) {
                return Err((n, format!("mission: expected {expected}, found {index:?}")));
            }
            let row: Vec<bool> = cells
                .enumerate()
                .map(|(i, c)| match c {
                    "0" => Ok(false),
                    "1" => Ok(true),
                    _ => Err((n, format!("{}: {c:?} is not 0 or 1", points.get(i).map_or("extra column", |s| s)))),
                })
                .collect::<Result<_, _>>()?;
            if row.len() != points.len() {
                return Err((n, format!("{} values for {} points", row.len(), points.len())));
            }
            missions.push(row);
        }
        Ok(EventTrace { points, missions })
    }

    /// The trace as file text.
    pub fn to_csv(&self) -> String {
        let mut out = String::from("# staygo-agent event trace: one row per mission, 1 = event\nmission");
        for id in &self.points {
            let _ = write!(out, ",{id}");
        }
        out.push('\n');
        for (k, row) in self.missions.iter().enumerate() {
            let _ = write!(out, "{}", k + 1);
            for &e in row {
                out.push_str(if e { ",1" } else { ",0" });
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        let t = EventTrace {
            points: vec!["a".into(), "b".into()],
            missions: vec![vec![true, false], vec![false, false], vec![true, true]],
        };
        assert_eq!(EventTrace::parse(&t.to_csv()), Ok(t));
    }

    #[test]
    fn bad_rows_name_the_line_and_column() {
        let text = "mission,a,b\n1,0,1\n2,0,x\n";
        assert_eq!(EventTrace::parse(text), Err((3, "b: \"x\" is not 0 or 1".into())));
        assert_eq!(EventTrace::parse("mission,a\n2,1\n"), Err((2, "mission: expected 1, found \"2\"".into())));
        assert_eq!(EventTrace::parse("mission,a,b\n1,1\n"), Err((2, "1 values for 2 points".into())));
        assert!(EventTrace::parse("# only a comment\n").is_err());
        assert!(EventTrace::parse("when,a\n").is_err());
    }
}
