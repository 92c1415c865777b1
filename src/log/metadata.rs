//! The typed metadata records of a truthsim log and their string-map form (`docs/log-format.md`,
//! "Metadata").
//!
//! Owns `truthsim.run_config` ([`RunConfig`]), `truthsim.acceptance` ([`AcceptanceSummary`]) and
//! `truthsim.run_status` ([`Status`]): which keys exist, how values are spelled (every value is a
//! string; numbers in shortest round-trip form, arrays as JSON text) and how they are parsed back
//! with key-path errors. No file I/O here.

use std::collections::BTreeMap;

use crate::error::InputError;

/// `truthsim.run_config` `format` value; bumped on any incompatible change of the log layout.
pub const FORMAT: &str = "truthsim.log/1";

/// Name of the metadata record holding the effective [`RunConfig`]; the first record of a log.
pub const RUN_CONFIG: &str = "truthsim.run_config";
/// Name of the metadata record holding the [`AcceptanceSummary`]; present when the tests ran.
pub const ACCEPTANCE: &str = "truthsim.acceptance";
/// Name of the metadata record holding the [`Status`] and the number of completed runs; the last
/// record of a log, and a log without it is refused as unfinished.
pub const RUN_STATUS: &str = "truthsim.run_status";
/// Name of the design filters' metadata record (key `filters`: a JSON list of
/// `{name, states, verdict, max_sigma_ratio}`).
pub const FILTERS: &str = "truthsim.filters";

/// The effective configuration of a run, after command-line overrides: what `check` re-runs the
/// tests with.
///
/// `dt_ns` must equal `dt_s` in whole nanoseconds; message log_times are `step · dt_ns` and message
/// times `t = step · dt_s` (the same product as `TimeGrid::time`). Epochs are `0..=steps`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// truthsim version that wrote the log (default: this crate's version).
    pub version: String,
    /// Scenario name.
    pub scenario: String,
    /// Master seed of every random stream of the run (written as a decimal string).
    pub seed: u64,
    /// Runs requested (the status record says how many completed).
    pub runs: u64,
    /// Step length dt in seconds (shortest round-trip form).
    pub dt_s: f64,
    /// The same step in whole nanoseconds: message log_time = step · dt_ns.
    pub dt_ns: u64,
    /// Number of steps K; the run covers epochs 0..=K, duration K·dt_s.
    pub steps: u64,
    /// State names, length n.
    pub states: Vec<String>,
    /// State units, length n.
    pub units: Vec<String>,
    /// Measurement component names, length m (empty without a measurement model).
    pub measurements: Vec<String>,
    /// A measurement every this many steps (0 without a measurement model).
    pub measurement_every: u64,
    /// Discretization actually used, e.g. `exact (van-loan)`.
    pub qd_method: String,
    /// Description of the random generator and the stream contract.
    pub rng: String,
    /// Moment topics carry every `record_every`-th epoch (≥ 1).
    pub record_every: u64,
    /// Acceptance checkpoint steps, ascending.
    pub checkpoints: Vec<u64>,
    /// Sets of checkpoint steps of the joint-in-time tests.
    pub joint_checkpoints: Vec<Vec<u64>>,
    /// Runs 0..keep_runs are logged on `/runs/<i>/state`.
    pub keep_runs: u64,
    /// Runs 0..sample_runs are in the bounded raw sample on `/checkpoints/samples`.
    pub sample_runs: u64,
    /// Anything else the caller wants recorded (keys must not collide with the fixed ones).
    pub extra: BTreeMap<String, String>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            version: env!("CARGO_PKG_VERSION").to_string(),
            scenario: String::new(),
            seed: 0,
            runs: 0,
            dt_s: 0.0,
            dt_ns: 0,
            steps: 0,
            states: Vec::new(),
            units: Vec::new(),
            measurements: Vec::new(),
            measurement_every: 0,
            qd_method: String::new(),
            rng: String::new(),
            record_every: 1,
            checkpoints: Vec::new(),
            joint_checkpoints: Vec::new(),
            keep_runs: 0,
            sample_runs: 0,
            extra: BTreeMap::new(),
        }
    }
}

/// Keys of `truthsim.run_config` that [`RunConfig`] owns (`duration_s` is derived, written for
/// people and checked on reading).
const RUN_CONFIG_KEYS: [&str; 20] = [
    "format",
    "version",
    "scenario",
    "seed",
    "runs",
    "dt_s",
    "dt_ns",
    "steps",
    "duration_s",
    "states",
    "units",
    "measurements",
    "measurement_every",
    "qd_method",
    "rng",
    "record_every",
    "checkpoints",
    "joint_checkpoints",
    "keep_runs",
    "sample_runs",
];

/// Shortest round-trip text of a finite f64 (JSON number syntax, `1e-300` not 300 zeros).
pub(crate) fn f64_text(x: f64) -> String {
    debug_assert!(x.is_finite());
    serde_json::to_string(&x).expect("finite f64 serializes")
}

fn json_text<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("plain data serializes")
}

impl RunConfig {
    /// Number of states n.
    pub fn n(&self) -> usize {
        self.states.len()
    }

    /// Number of measurement components m.
    pub fn m(&self) -> usize {
        self.measurements.len()
    }

    /// Exclusive bound of the `state` index of an acceptance record of `test`: m for the tests of
    /// the measurement moments (`y_…`, the index is a measurement component), n otherwise.
    pub fn index_bound(&self, test: &str) -> usize {
        if test.starts_with(crate::acceptance::MEASUREMENT_PREFIX) {
            self.m()
        } else if test.starts_with(crate::acceptance::ERROR_PREFIX) {
            // A design state index: the log's config does not bound it.
            i64::MAX as usize
        } else {
            self.n()
        }
    }

    /// Duration K·dt_s, in seconds.
    pub fn duration_s(&self) -> f64 {
        self.steps as f64 * self.dt_s
    }

    /// Time of epoch `step` in seconds (the same product as `TimeGrid::time`).
    pub fn time(&self, step: u64) -> f64 {
        step as f64 * self.dt_s
    }

    /// Checks internal consistency; keys are reported as `truthsim.run_config.<key>`.
    pub fn check(&self) -> Result<(), InputError> {
        let err =
            |key: &str, reason: String| Err(InputError::at(format!("{RUN_CONFIG}.{key}"), reason));
        if self.states.is_empty() {
            return err("states", "must name at least one state".into());
        }
        if self.units.len() != self.states.len() {
            return err(
                "units",
                format!(
                    "has {} entries for {} states",
                    self.units.len(),
                    self.states.len()
                ),
            );
        }
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return err("dt_s", format!("must be finite and > 0, got {}", self.dt_s));
        }
        // The same rounding as `TimeGrid` (which has already checked dt_s is whole nanoseconds).
        if self.dt_ns == 0 || self.dt_ns as f64 != (self.dt_s * 1e9).round() {
            return err(
                "dt_ns",
                format!(
                    "{} is not dt_s = {} s in whole nanoseconds",
                    self.dt_ns, self.dt_s
                ),
            );
        }
        if self.steps == 0 {
            return err("steps", "must be >= 1".into());
        }
        if self.steps.checked_mul(self.dt_ns).is_none() {
            return err(
                "steps",
                format!(
                    "{} steps of {} ns overflow a u64 log_time",
                    self.steps, self.dt_ns
                ),
            );
        }
        if self.record_every == 0 {
            return err("record_every", "must be >= 1".into());
        }
        if self.measurements.is_empty() != (self.measurement_every == 0) {
            return err(
                "measurement_every",
                format!(
                    "is {} with {} measurement components (0 exactly when there are none)",
                    self.measurement_every,
                    self.measurements.len()
                ),
            );
        }
        if !self.checkpoints.windows(2).all(|w| w[0] < w[1]) {
            return err("checkpoints", "must be strictly ascending".into());
        }
        if let Some(&k) = self.checkpoints.iter().find(|&&k| k > self.steps) {
            return err(
                "checkpoints",
                format!("step {k} is beyond the last step {}", self.steps),
            );
        }
        for (i, set) in self.joint_checkpoints.iter().enumerate() {
            if set.len() < 2 {
                return err(
                    &format!("joint_checkpoints[{i}]"),
                    "needs at least 2 steps".into(),
                );
            }
            if let Some(k) = set.iter().find(|k| !self.checkpoints.contains(k)) {
                return err(
                    &format!("joint_checkpoints[{i}]"),
                    format!("step {k} is not a checkpoint"),
                );
            }
        }
        if self.keep_runs > self.runs {
            return err(
                "keep_runs",
                format!("{} > runs = {}", self.keep_runs, self.runs),
            );
        }
        if self.sample_runs > self.runs {
            return err(
                "sample_runs",
                format!("{} > runs = {}", self.sample_runs, self.runs),
            );
        }
        if let Some(k) = self
            .extra
            .keys()
            .find(|k| RUN_CONFIG_KEYS.contains(&k.as_str()))
        {
            return err(k, "is a fixed key and cannot be given in `extra`".into());
        }
        Ok(())
    }

    /// The string map written as `truthsim.run_config`.
    pub(crate) fn to_metadata(&self) -> BTreeMap<String, String> {
        let mut m = self.extra.clone();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", FORMAT.into());
        put("version", self.version.clone());
        put("scenario", self.scenario.clone());
        put("seed", self.seed.to_string());
        put("runs", self.runs.to_string());
        put("dt_s", f64_text(self.dt_s));
        put("dt_ns", self.dt_ns.to_string());
        put("steps", self.steps.to_string());
        put("duration_s", f64_text(self.duration_s()));
        put("states", json_text(&self.states));
        put("units", json_text(&self.units));
        put("measurements", json_text(&self.measurements));
        put("measurement_every", self.measurement_every.to_string());
        put("qd_method", self.qd_method.clone());
        put("rng", self.rng.clone());
        put("record_every", self.record_every.to_string());
        put("checkpoints", json_text(&self.checkpoints));
        put("joint_checkpoints", json_text(&self.joint_checkpoints));
        put("keep_runs", self.keep_runs.to_string());
        put("sample_runs", self.sample_runs.to_string());
        m
    }

    /// Parses and checks `truthsim.run_config`.
    pub(crate) fn from_metadata(m: &BTreeMap<String, String>) -> Result<RunConfig, InputError> {
        let f = Fields {
            map: m,
            record: RUN_CONFIG,
        };
        let format = f.string("format")?;
        if format != FORMAT {
            return Err(InputError::at(
                format!("{RUN_CONFIG}.format"),
                format!("is `{format}`; this truthsim reads `{FORMAT}`"),
            ));
        }
        let cfg = RunConfig {
            version: f.string("version")?,
            scenario: f.string("scenario")?,
            seed: f.parse("seed")?,
            runs: f.parse("runs")?,
            dt_s: f.parse("dt_s")?,
            dt_ns: f.parse("dt_ns")?,
            steps: f.parse("steps")?,
            states: f.json("states")?,
            units: f.json("units")?,
            measurements: f.json("measurements")?,
            measurement_every: f.parse("measurement_every")?,
            qd_method: f.string("qd_method")?,
            rng: f.string("rng")?,
            record_every: f.parse("record_every")?,
            checkpoints: f.json("checkpoints")?,
            joint_checkpoints: f.json("joint_checkpoints")?,
            keep_runs: f.parse("keep_runs")?,
            sample_runs: f.parse("sample_runs")?,
            extra: m
                .iter()
                .filter(|(k, _)| !RUN_CONFIG_KEYS.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        };
        cfg.check()?;
        let duration_s: f64 = f.parse("duration_s")?;
        if duration_s != cfg.duration_s() {
            return Err(InputError::at(
                format!("{RUN_CONFIG}.duration_s"),
                format!(
                    "is {duration_s} but steps * dt_s = {}",
                    f64_text(cfg.duration_s())
                ),
            ));
        }
        Ok(cfg)
    }
}

/// Reads typed values out of one metadata record with `record.key` error paths.
struct Fields<'a> {
    map: &'a BTreeMap<String, String>,
    record: &'a str,
}

impl Fields<'_> {
    fn raw(&self, key: &str) -> Result<&str, InputError> {
        self.map
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| InputError::at(format!("{}.{key}", self.record), "is missing"))
    }

    fn string(&self, key: &str) -> Result<String, InputError> {
        self.raw(key).map(str::to_string)
    }

    fn parse<T: std::str::FromStr>(&self, key: &str) -> Result<T, InputError>
    where
        T::Err: std::fmt::Display,
    {
        let v = self.raw(key)?;
        v.parse()
            .map_err(|e| InputError::at(format!("{}.{key}", self.record), format!("`{v}`: {e}")))
    }

    fn json<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, InputError> {
        let v = self.raw(key)?;
        serde_json::from_str(v)
            .map_err(|e| InputError::at(format!("{}.{key}", self.record), format!("`{v}`: {e}")))
    }
}

/// `truthsim.acceptance`: the verdict of the acceptance tests of the run.
#[derive(Debug, Clone, PartialEq)]
pub struct AcceptanceSummary {
    /// `accepted` or `rejected` (free text is kept as is).
    pub verdict: String,
    /// Family-wise α.
    pub alpha: f64,
    /// Number of tests in the family.
    pub tests: u64,
    /// Number of rejected tests.
    pub rejected: u64,
    /// Anything else (e.g. the multiple-testing method); keys must not collide with the fixed ones.
    pub extra: BTreeMap<String, String>,
}

const ACCEPTANCE_KEYS: [&str; 4] = ["verdict", "alpha", "tests", "rejected"];

impl AcceptanceSummary {
    pub(crate) fn check(&self) -> Result<(), InputError> {
        if !(self.alpha.is_finite() && self.alpha > 0.0 && self.alpha < 1.0) {
            return Err(InputError::at(
                format!("{ACCEPTANCE}.alpha"),
                format!("must be in (0, 1), got {}", self.alpha),
            ));
        }
        if self.rejected > self.tests {
            return Err(InputError::at(
                format!("{ACCEPTANCE}.rejected"),
                format!("{} > tests = {}", self.rejected, self.tests),
            ));
        }
        if let Some(k) = self
            .extra
            .keys()
            .find(|k| ACCEPTANCE_KEYS.contains(&k.as_str()))
        {
            return Err(InputError::at(
                format!("{ACCEPTANCE}.{k}"),
                "is a fixed key and cannot be given in `extra`",
            ));
        }
        Ok(())
    }

    pub(crate) fn to_metadata(&self) -> BTreeMap<String, String> {
        let mut m = self.extra.clone();
        m.insert("verdict".into(), self.verdict.clone());
        m.insert("alpha".into(), f64_text(self.alpha));
        m.insert("tests".into(), self.tests.to_string());
        m.insert("rejected".into(), self.rejected.to_string());
        m
    }

    pub(crate) fn from_metadata(m: &BTreeMap<String, String>) -> Result<Self, InputError> {
        let f = Fields {
            map: m,
            record: ACCEPTANCE,
        };
        let s = AcceptanceSummary {
            verdict: f.string("verdict")?,
            alpha: f.parse("alpha")?,
            tests: f.parse("tests")?,
            rejected: f.parse("rejected")?,
            extra: m
                .iter()
                .filter(|(k, _)| !ACCEPTANCE_KEYS.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        };
        s.check()?;
        Ok(s)
    }
}

/// `truthsim.run_status` `status`: whether every requested run finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Every requested run finished (`complete`).
    Complete,
    /// Stopped by Ctrl-C (`interrupted`): the log holds the runs that finished.
    Interrupted,
    /// A merge of some of the shards of an ensemble (`truthsim merge --allow-partial`,
    /// `partial`): every step of the shards it holds; the run config's `shards_missing` lists
    /// the blocks it lacks.
    Partial,
}

impl Status {
    /// The metadata spelling: `complete`, `interrupted` or `partial`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Complete => "complete",
            Status::Interrupted => "interrupted",
            Status::Partial => "partial",
        }
    }

    /// The status spelled `s` (exactly as [`Status::as_str`] writes it), `None` for anything else.
    pub fn parse(s: &str) -> Option<Status> {
        match s {
            "complete" => Some(Status::Complete),
            "interrupted" => Some(Status::Interrupted),
            "partial" => Some(Status::Partial),
            _ => None,
        }
    }

    /// The `truthsim.run_status` record; `steps_completed` only when an interrupted run kept
    /// fewer steps than the run config's.
    pub(crate) fn to_metadata(
        self,
        runs_completed: u64,
        steps_completed: Option<u64>,
    ) -> BTreeMap<String, String> {
        let mut m = BTreeMap::from([
            ("status".to_string(), self.as_str().to_string()),
            ("runs_completed".to_string(), runs_completed.to_string()),
        ]);
        if let Some(k) = steps_completed {
            m.insert("steps_completed".to_string(), k.to_string());
        }
        m
    }

    /// The status, the runs completed and the steps completed (None: every step).
    pub(crate) fn from_metadata(
        m: &BTreeMap<String, String>,
    ) -> Result<(Status, u64, Option<u64>), InputError> {
        let f = Fields {
            map: m,
            record: RUN_STATUS,
        };
        let s = f.string("status")?;
        let status = Status::parse(&s).ok_or_else(|| {
            InputError::at(
                format!("{RUN_STATUS}.status"),
                format!("is `{s}`, expected `complete`, `interrupted` or `partial`"),
            )
        })?;
        let steps = m
            .contains_key("steps_completed")
            .then(|| f.parse("steps_completed"))
            .transpose()?;
        Ok((status, f.parse("runs_completed")?, steps))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> RunConfig {
        RunConfig {
            scenario: "double_integrator".into(),
            seed: u64::MAX,
            runs: 1000,
            dt_s: 0.01,
            dt_ns: 10_000_000,
            steps: 1000,
            states: vec!["p".into(), "v".into()],
            units: vec!["m".into(), "m/s".into()],
            qd_method: "exact (van-loan)".into(),
            rng: "xoshiro256++".into(),
            checkpoints: vec![1, 2, 5, 10, 1000],
            joint_checkpoints: vec![vec![5, 10, 1000]],
            keep_runs: 3,
            sample_runs: 1000,
            extra: BTreeMap::from([("duration_override_s".into(), "10".into())]),
            ..RunConfig::default()
        }
    }

    #[test]
    fn run_config_round_trips_through_strings() {
        let cfg = config();
        cfg.check().unwrap();
        let m = cfg.to_metadata();
        assert_eq!(m["seed"], "18446744073709551615");
        assert_eq!(m["dt_s"], "0.01");
        assert_eq!(m["states"], r#"["p","v"]"#);
        assert_eq!(m["duration_s"], "10.0");
        assert_eq!(RunConfig::from_metadata(&m).unwrap(), cfg);
    }

    #[test]
    fn bad_run_config_values_name_their_key() {
        let mut m = config().to_metadata();
        m.insert("runs".into(), "many".into());
        let e = RunConfig::from_metadata(&m).unwrap_err();
        assert_eq!(e.key, "truthsim.run_config.runs");
        m.remove("runs");
        let e = RunConfig::from_metadata(&m).unwrap_err();
        assert_eq!(e.reason, "is missing");
        let mut m = config().to_metadata();
        m.insert("format".into(), "truthsim.log/9".into());
        assert!(
            RunConfig::from_metadata(&m)
                .unwrap_err()
                .reason
                .contains("truthsim.log/1")
        );
        let mut cfg = config();
        cfg.joint_checkpoints = vec![vec![5, 7]];
        assert_eq!(
            cfg.check().unwrap_err().key,
            "truthsim.run_config.joint_checkpoints[0]"
        );
        let mut cfg = config();
        cfg.dt_ns = 10_000_001;
        assert_eq!(cfg.check().unwrap_err().key, "truthsim.run_config.dt_ns");
    }

    #[test]
    fn shortest_float_text() {
        assert_eq!(f64_text(1e-300), "1e-300");
        assert_eq!(f64_text(0.1 + 0.2), "0.30000000000000004");
        assert_eq!("0.30000000000000004".parse::<f64>().unwrap(), 0.1 + 0.2);
    }
}
