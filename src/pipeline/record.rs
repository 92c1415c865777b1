//! The mapping between a run and its log, both ways.
//!
//! Owns what of a [`Prepared`] run goes into the log's metadata ([`RunConfig`]) and the records
//! written after the ensemble (checkpoints, the joint stack, the bounded sample, the acceptance
//! results), and the way back: a scenario made to match a log's effective run
//! ([`scenario_for_log`]). The streamed records (moments, kept runs) are `logged`'s; the byte
//! format is `log`'s; the numbers are the engine's and the tests'. Nothing is computed here.

use super::{Evidence, Prepared};
use crate::acceptance::AcceptanceReport;
use crate::error::{Error, InputError};
use crate::log::{
    AcceptanceRecord, AcceptanceSummary, AttachmentData, LogWriter, RunConfig, RunLog,
};
use crate::scenario::Scenario;

/// The scenario attached to a log — `scenario.toml` and the files it references — named
/// `<shown>:scenario.toml` in errors; `hint` ends the error when there is none (what to do
/// instead).
///
/// # Errors
/// No UTF-8 `scenario.toml` attachment (at key `attachments` of file `shown`), or a scenario
/// that does not parse.
pub fn attached_scenario(
    attachments: &[AttachmentData],
    shown: &str,
    hint: &str,
) -> Result<Scenario, Error> {
    let text = attachments
        .iter()
        .find(|a| a.name == "scenario.toml")
        .and_then(|a| std::str::from_utf8(&a.data).ok())
        .ok_or_else(|| {
            InputError::at(
                "attachments",
                format!("the log has no scenario.toml attachment{hint}"),
            )
            .in_file(shown)
        })?;
    let files: Vec<(String, Vec<u8>)> = attachments
        .iter()
        .filter(|a| a.name != "scenario.toml")
        .map(|a| (a.name.clone(), a.data.clone()))
        .collect();
    let origin = format!("{shown}:scenario.toml");
    Ok(Scenario::parse_with_attachments(text, &origin, &files)?)
}

/// How the note of [`scenario_for_log`] begins when it drops the measurement tests.
pub const MEASUREMENTS_SKIPPED: &str = "measurement tests skipped";

/// A scenario made to match a log's effective run: the same duration (steps·dt) as the log.
/// Errors when the states or the time step differ (the log cannot be checked against it).
pub fn scenario_for_log(
    scenario: &Scenario,
    log: &RunLog,
    what: &str,
) -> Result<Scenario, InputError> {
    let cfg = &log.config;
    let names = scenario.model.state_names();
    if names != cfg.states {
        return Err(InputError::at(
            what,
            format!(
                "the scenario's states {:?} differ from the log's {:?}",
                names, cfg.states
            ),
        ));
    }
    if scenario.grid.dt_ns() != cfg.dt_ns {
        return Err(InputError::at(
            what,
            format!(
                "the scenario's dt_s = {} differs from the log's {}",
                scenario.grid.dt_s(),
                cfg.dt_s
            ),
        ));
    }
    let mut s = if scenario.grid.steps() as u64 != cfg.steps {
        scenario.with_duration(cfg.steps as f64 * cfg.dt_s)?
    } else {
        scenario.clone()
    };
    s.ensemble.runs = cfg.runs;
    s.ensemble.seed = cfg.seed;
    // The measurement tests compare the log's y moments with this scenario's H and R: only
    // meaningful for the same measurement vector. Otherwise the states are still checked.
    let y_names = s.model.measurement_names();
    if y_names != cfg.measurements.as_slice()
        && !(y_names.is_empty() && cfg.measurements.is_empty())
    {
        let note = format!(
            "{MEASUREMENTS_SKIPPED}: the scenario's measurements {:?} differ from the log's {:?}",
            y_names, cfg.measurements
        );
        s.model = s
            .model
            .with_parts(|p| {
                p.h = None;
                p.r = None;
                p.measurement_names.clear();
            })
            .map_err(|e| InputError::at(what, e.reason))?;
        s.notes.push(note);
    }
    Ok(s)
}

impl Prepared {
    /// The effective run configuration recorded in the log (`truthsim.run_config`).
    pub fn run_config(&self, checkpoints: &[usize], joint: &[usize]) -> RunConfig {
        let p = self;
        let s = &p.scenario;
        let m = &s.model;
        let mut extra = std::collections::BTreeMap::new();
        extra.insert("scenario_origin".to_string(), s.source.origin.clone());
        if let Some(mu) = &s.mutation {
            extra.insert("mutation".to_string(), mu.description.clone());
        }
        extra.insert(
            "joint_test_steps".to_string(),
            serde_json::to_string(joint).unwrap_or_default(),
        );
        extra.insert(
            "alpha".to_string(),
            serde_json::to_string(&s.acceptance.alpha).unwrap_or_default(),
        );
        if let Some(shard) = p.shard() {
            extra.insert("shard".to_string(), shard.to_json());
        }
        RunConfig {
            scenario: s.name.clone(),
            seed: s.ensemble.seed,
            runs: s.ensemble.runs,
            dt_s: s.grid.dt_s(),
            dt_ns: s.grid.dt_ns(),
            steps: s.grid.steps() as u64,
            states: m.state_names(),
            units: m.states().iter().map(|st| st.unit.clone()).collect(),
            measurements: m.measurement_names().to_vec(),
            measurement_every: if m.h().is_some() {
                s.measurement_every as u64
            } else {
                0
            },
            qd_method: p.simulated_description(),
            rng: crate::engine::seed::RNG_DESCRIPTION.to_string(),
            record_every: s.record_every as u64,
            checkpoints: checkpoints.iter().map(|&k| k as u64).collect(),
            // The log carries the moments stacked over every checkpoint; the joint-in-time test
            // uses the subset `joint_test_steps` of them.
            // (none when there are fewer than two checkpoints: a run of one step).
            joint_checkpoints: if checkpoints.len() >= 2 {
                vec![checkpoints.iter().map(|&k| k as u64).collect()]
            } else {
                Vec::new()
            },
            keep_runs: s.ensemble.keep_runs as u64,
            sample_runs: (s.ensemble.runs as usize).min(crate::engine::DEFAULT_SAMPLE_CAP) as u64,
            extra,
            ..RunConfig::default()
        }
    }
}

/// Writes the checkpoint records of a finished (or interrupted) ensemble: the moments at each
/// checkpoint, the joint stack over them and the bounded sample (`/checkpoints/...`).
pub fn write_checkpoints(log: &mut LogWriter, ev: &Evidence) -> Result<(), Error> {
    for c in &ev.checkpoints {
        log.write_checkpoint(c.step as u64, c.runs, &c.mean, &c.cov)?;
    }
    if let Some(j) = &ev.joint
        && j.runs >= 2
        && j.steps.len() >= 2
    {
        let steps: Vec<u64> = j.steps.iter().map(|&k| k as u64).collect();
        log.write_joint(&steps, j.runs, &j.mean, &j.cov)?;
    }
    for s in &ev.samples {
        if !s.states.is_empty() {
            log.write_samples(s.step as u64, 0, &s.states)?;
        }
    }
    Ok(())
}

/// The acceptance results as log records.
pub fn records(report: &AcceptanceReport) -> Vec<AcceptanceRecord> {
    report
        .tests
        .iter()
        .map(|t| AcceptanceRecord {
            test: t.test.clone(),
            state: t.state,
            step: t.step as u64,
            statistic: t.statistic,
            dof: t.dof,
            p_value: t.p_value,
            p_adjusted: t.p_adjusted,
            passed: t.passed,
        })
        .collect()
}

/// Writes `/acceptance/results` and `truthsim.acceptance`.
pub fn write_acceptance(log: &mut LogWriter, report: &AcceptanceReport) -> Result<(), Error> {
    let recs = records(report);
    let mut extra = std::collections::BTreeMap::new();
    extra.insert("multiple_testing".to_string(), "holm".to_string());
    extra.insert(
        "structural_failures".to_string(),
        report.structural_failures().count().to_string(),
    );
    let summary = AcceptanceSummary {
        verdict: report.verdict.as_str().to_string(),
        alpha: report.alpha,
        tests: recs.len() as u64,
        rejected: recs.iter().filter(|r| !r.passed).count() as u64,
        extra,
    };
    log.write_acceptance(&recs, &summary)?;
    Ok(())
}

/// `/filter/<f>/nees`, `/filter/<f>/nis` and `/filter/<f>/consistency` of every design filter,
/// then the `truthsim.filters` metadata (`docs/log-format.md`, "Design filters").
///
/// # Errors
/// The log's I/O errors; a non-finite value.
pub fn write_filter_verdicts(
    log: &mut LogWriter,
    s: &crate::scenario::Scenario,
    filters: &[super::FilterVerdicts],
) -> Result<(), Error> {
    if filters.is_empty() {
        return Ok(());
    }
    let mut list = Vec::new();
    for (d, f) in s.filters.iter().zip(filters) {
        let c = &f.consistency;
        for t in c.nees.iter().chain(&c.nis) {
            let msg = crate::log::FilterStatistic {
                t: log.config().time(t.step as u64),
                step: t.step as u64,
                runs: t.runs,
                mean_nees: (t.test == "nees").then_some(t.mean),
                mean_nis: (t.test == "nis").then_some(t.mean),
                dof: t.dof as u64,
                p_value: t.p_value,
            };
            let topic = crate::log::schema::filter_topic(&d.name, &t.test);
            log.write_filter(&topic, t.step as u64, &msg, &[&[t.mean, t.p_value]])?;
        }
        let topic = crate::log::schema::filter_topic(&d.name, "consistency");
        for t in c.nees.iter().chain(&c.nis) {
            let rec = serde_json::json!({
                "test": t.test,
                "state": -1,
                "step": t.step,
                "statistic": t.statistic,
                "dof": (t.runs as f64) * t.dof as f64,
                "p_value": t.p_value,
                "p_adjusted": t.p_adjusted,
                "passed": t.passed,
            });
            log.write_filter(&topic, t.step as u64, &rec, &[&[t.statistic, t.p_value]])?;
        }
        let ratios = super::sigma_ratios_json(&f.max_sigma_ratio);
        list.push(serde_json::json!({
            "name": d.name,
            "states": d.state_names(),
            "verdict": c.verdict.as_str(),
            "max_sigma_ratio": ratios,
        }));
    }
    let mut map = std::collections::BTreeMap::new();
    map.insert(
        "filters".to_string(),
        serde_json::Value::Array(list).to_string(),
    );
    log.write_metadata(crate::log::metadata::FILTERS, map)
}

/// `/filter/<f>/checkpoints/joint` (keys in the order the log has always had them).
#[derive(serde::Serialize)]
struct FilterJointMsg<'a> {
    cov: &'a [f64],
    mean: &'a [f64],
    runs: u64,
    step: u64,
    steps: &'a [usize],
    t: f64,
}

/// `/filter/<f>/checkpoints/samples` at one checkpoint.
#[derive(serde::Serialize)]
struct FilterSamplesMsg {
    first_run: u64,
    runs: usize,
    step: usize,
    t: f64,
    x: Vec<f64>,
}

/// What `check` needs to re-run a design filter's two verdicts from the log alone
/// (`docs/filters.md` §4.3): per filter `/filter/<f>/checkpoints/moments` (its error moments at
/// every checkpoint), `/filter/<f>/checkpoints/innovations` (its innovation moments at the
/// checkpoints that are measurement epochs), `/filter/<f>/checkpoints/joint` (its error stacked
/// over every checkpoint) and `/filter/<f>/checkpoints/samples` (the errors of the bounded
/// sample's runs, one message per checkpoint).
///
/// # Errors
/// The log's I/O errors; a non-finite value.
pub fn write_filter_checkpoints(
    log: &mut LogWriter,
    s: &crate::scenario::Scenario,
    runs: &[super::FilterRun],
) -> Result<(), Error> {
    use crate::log::schema::filter_topic;
    let mut samples: Vec<(String, u64, FilterSamplesMsg)> = Vec::new();
    for (d, f) in s.filters.iter().zip(runs) {
        for (what, list) in [
            ("checkpoints/moments", &f.errors),
            ("checkpoints/innovations", &f.innovations),
        ] {
            let topic = filter_topic(&d.name, what);
            for m in list {
                log.write_filter_moments(&topic, m.step as u64, m.runs, &m.mean, &m.cov)?;
            }
        }
        let j = &f.joint;
        if j.runs >= 2 && !j.steps.is_empty() && !j.mean.is_empty() {
            let last = *j.steps.iter().max().expect("steps") as u64;
            let msg = FilterJointMsg {
                cov: &j.cov,
                mean: &j.mean,
                runs: j.runs,
                step: last,
                steps: &j.steps,
                t: log.config().time(last),
            };
            let topic = filter_topic(&d.name, "checkpoints/joint");
            log.write_filter(&topic, last, &msg, &[&j.mean, &j.cov])?;
        }
        let md = d.m_d();
        let c = j.steps.len();
        if f.sample.runs > 0 && c > 0 && f.sample.states.len() == f.sample.runs * c * md {
            let topic = filter_topic(&d.name, "checkpoints/samples");
            samples.extend(j.steps.iter().enumerate().map(|(b, &k)| {
                let x: Vec<f64> = (0..f.sample.runs)
                    .flat_map(|r| {
                        let at = (r * c + b) * md;
                        f.sample.states[at..at + md].iter().copied()
                    })
                    .collect();
                let msg = FilterSamplesMsg {
                    first_run: 0,
                    runs: f.sample.runs,
                    step: k,
                    t: log.config().time(k as u64),
                    x,
                };
                (topic.clone(), k as u64, msg)
            }));
        }
    }
    // The samples are most of the numbers: encoded in parallel, written in order.
    let msgs: Vec<_> = samples
        .iter()
        .map(|(topic, k, msg)| (topic.clone(), *k, msg, vec![msg.x.as_slice()]))
        .collect();
    log.write_filter_all(&msgs)?;
    Ok(())
}
