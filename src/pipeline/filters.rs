//! The covariance analysis of a scenario's design filters (`docs/filters.md` §3): each
//! `[[filter]]` walked against the scenario's truth model, its moments kept at the steps asked.

use crate::error::Error;
use crate::filter::{AnalysisSummary, FilterMoments, analyze};
use crate::scenario::Scenario;

/// One filter's analysis.
#[derive(Debug, Clone)]
pub struct FilterAnalysis {
    /// The filter's name.
    pub name: String,
    /// Its design states.
    pub states: Vec<String>,
    /// The moments at the steps asked, in step order.
    pub moments: Vec<FilterMoments>,
    /// The whole walk's summary (the largest actual / reported σ per design state).
    pub summary: AnalysisSummary,
}

/// Every filter of `s`, its moments kept at the steps `record` picks.
///
/// # Errors
/// A discretization failure or an innovation covariance that is not positive definite.
pub fn analyze_filters(
    s: &Scenario,
    record: &dyn Fn(usize) -> bool,
) -> Result<Vec<FilterAnalysis>, Error> {
    s.filters
        .iter()
        .map(|d| {
            let mut moments = Vec::new();
            let summary = analyze(
                &s.model,
                &s.grid,
                s.measurement_every,
                d,
                record,
                &mut |m| moments.push(m),
            )?;
            Ok(FilterAnalysis {
                name: d.name.clone(),
                states: d.state_names(),
                moments,
                summary,
            })
        })
        .collect()
}
