//! The plots of a build without the `research` feature: none. The evaluation warns and writes
//! everything else (tables, CSV, JSON); build with default features for the PNGs.

use std::path::Path;

use crate::eval::report::ScenarioResult;

/// Why a plot was not drawn (the evaluation warns and goes on).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlotError {
    #[error("built without the `research` feature: no plots (rebuild with default features)")]
    Disabled,
}

/// Draws nothing: this build has no plotting library.
pub fn draw(_path: &Path, _result: &ScenarioResult) -> Result<(), PlotError> {
    Err(PlotError::Disabled)
}

/// Draws no map: this build has no plotting library.
pub fn draw_map(_path: &Path, _report: &crate::report::Report) -> Result<(), PlotError> {
    Err(PlotError::Disabled)
}
