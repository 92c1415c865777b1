//! Topic names, schema names and the JSON schemas of every topic of a truthsim log.
//!
//! Owns the text of the schemas (`jsonschema` encoding, top-level `"type": "object"`, every field
//! described, `additionalProperties: false`) so the writer, the reader, the tests and
//! `docs/log-format.md` agree on one definition. No I/O here.

/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// Topic of the propagated analytic μ_k, P_k at every recorded epoch (`truthsim.Moments`,
/// `runs` = 0).
pub const TOPIC_ANALYTIC: &str = "/analytic/moments";
/// Topic of the ensemble's sample mean and unbiased sample covariance at every recorded epoch
/// (`truthsim.Moments`).
pub const TOPIC_ENSEMBLE: &str = "/ensemble/moments";
/// Topic of the sample moments of the measurements y = Hx + v at the recorded measurement epochs
/// (`truthsim.Moments`; absent without a measurement model).
pub const TOPIC_MEASUREMENTS: &str = "/measurements/moments";
/// Topic of the ensemble moments at every acceptance checkpoint, whatever the decimation
/// (`truthsim.Moments`).
pub const TOPIC_CHECKPOINT_MOMENTS: &str = "/checkpoints/moments";
/// Topic of the stacked sample moments of each joint-in-time checkpoint set, at its last step
/// (`truthsim.JointMoments`).
pub const TOPIC_CHECKPOINT_JOINT: &str = "/checkpoints/joint";
/// Topic of the raw states of the first `sample_runs` runs at every checkpoint, in blocks
/// (`truthsim.CheckpointSample`), for the normality and innovation tests.
pub const TOPIC_CHECKPOINT_SAMPLES: &str = "/checkpoints/samples";
/// Topic of the acceptance results, one message per test at its checkpoint's log_time
/// (`truthsim.AcceptanceResult`).
pub const TOPIC_ACCEPTANCE: &str = "/acceptance/results";

/// `/runs/<i>/state` for kept run `i`.
pub fn run_topic(run: u64) -> String {
    format!("/runs/{run}/state")
}

/// The run index of a `/runs/<i>/state` topic (`None` for any other topic).
pub fn parse_run_topic(topic: &str) -> Option<u64> {
    let rest = topic.strip_prefix("/runs/")?.strip_suffix("/state")?;
    if rest.is_empty() || !rest.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    // A canonical index only ("007" is not run 7), so topic ↔ index is one-to-one.
    if rest.len() > 1 && rest.starts_with('0') {
        return None;
    }
    rest.parse().ok()
}

/// Prefix of a design filter's topics, `/filter/<name>/…`.
pub const FILTER_PREFIX: &str = "/filter/";

/// `/filter/<f>/<what>` for design filter `f`.
pub fn filter_topic(filter: &str, what: &str) -> String {
    format!("{FILTER_PREFIX}{filter}/{what}")
}

/// The filter name and the rest of a `/filter/<f>/<what>` topic (the name holds no `/`).
pub fn parse_filter_topic(topic: &str) -> Option<(&str, &str)> {
    let rest = topic.strip_prefix(FILTER_PREFIX)?;
    let (name, what) = rest.split_once('/')?;
    (!name.is_empty()).then_some((name, what))
}

/// The schema of a design filter's topic, by what follows its name.
fn filter_schema(what: &str) -> Option<&'static str> {
    match what {
        "error/moments"
        | "analytic/moments"
        | "reported/moments"
        | "checkpoints/moments"
        | "checkpoints/innovations" => Some(SCHEMA_MOMENTS),
        "checkpoints/joint" => Some(SCHEMA_JOINT),
        "checkpoints/samples" => Some(SCHEMA_SAMPLES),
        "consistency" => Some(SCHEMA_ACCEPTANCE),
        "nees" | "nis" => Some(SCHEMA_FILTER_STATISTIC),
        _ => {
            let run = what.strip_prefix("runs/")?.strip_suffix("/error")?;
            parse_run_topic(&format!("/runs/{run}/state")).map(|_| SCHEMA_FILTER_RUN)
        }
    }
}

/// The schema of a truthsim topic (kept runs included); `None` for any other topic.
pub fn schema_of(topic: &str) -> Option<&'static str> {
    if let Some((_, what)) = parse_filter_topic(topic) {
        return filter_schema(what);
    }
    match topic {
        TOPIC_ANALYTIC | TOPIC_ENSEMBLE | TOPIC_MEASUREMENTS | TOPIC_CHECKPOINT_MOMENTS => {
            Some(SCHEMA_MOMENTS)
        }
        TOPIC_CHECKPOINT_JOINT => Some(SCHEMA_JOINT),
        TOPIC_CHECKPOINT_SAMPLES => Some(SCHEMA_SAMPLES),
        TOPIC_ACCEPTANCE => Some(SCHEMA_ACCEPTANCE),
        _ if parse_run_topic(topic).is_some() => Some(SCHEMA_RUN_STATE),
        _ => None,
    }
}

/// Schema name of the moment topics; its text is [`MOMENTS_JSON`].
pub const SCHEMA_MOMENTS: &str = "truthsim.Moments";
/// Schema name of the kept-run topics `/runs/<i>/state`.
pub const SCHEMA_RUN_STATE: &str = "truthsim.RunState";
/// Schema name of a filter's `/filter/<f>/nees` and `/filter/<f>/nis`.
pub const SCHEMA_FILTER_STATISTIC: &str = "truthsim.FilterStatistic";
/// Schema name of a filter's kept-run topics `/filter/<f>/runs/<i>/error`.
pub const SCHEMA_FILTER_RUN: &str = "truthsim.FilterRun";
/// Schema name of [`TOPIC_CHECKPOINT_JOINT`].
pub const SCHEMA_JOINT: &str = "truthsim.JointMoments";
/// Schema name of [`TOPIC_CHECKPOINT_SAMPLES`].
pub const SCHEMA_SAMPLES: &str = "truthsim.CheckpointSample";
/// Schema name of [`TOPIC_ACCEPTANCE`].
pub const SCHEMA_ACCEPTANCE: &str = "truthsim.AcceptanceResult";

/// `/analytic/moments`, `/ensemble/moments`, `/measurements/moments`, `/checkpoints/moments`.
pub const MOMENTS_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.Moments",
  "description": "Mean and covariance of the state (or of the measurement) at one epoch. Analytic: the propagated mu_k, P_k, runs = 0. Ensemble: the sample mean and the unbiased sample covariance about the sample mean over runs runs.",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "epoch time t_k = step * dt_s [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "epoch index k; log_time = k * dt_ns" },
    "runs": { "type": "integer", "minimum": 0, "description": "number of runs in the sample (0 for analytic moments)" },
    "mean": { "type": "array", "items": { "type": "number" }, "description": "mean, one entry per state, in the state's unit" },
    "std": { "type": "array", "items": { "type": "number", "minimum": 0 }, "description": "standard deviation sqrt(diag(cov)), one entry per state, in the state's unit" },
    "cov": { "type": "array", "items": { "type": "number" }, "description": "covariance, n*n entries, row-major: cov[i*n + j]" }
  },
  "required": ["t", "step", "runs", "mean", "std", "cov"],
  "additionalProperties": false
}"#;

/// `/runs/<i>/state`.
pub const RUN_STATE_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.RunState",
  "description": "The state of one kept run at one epoch, and its simulated measurement at measurement epochs.",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "epoch time t_k = step * dt_s [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "epoch index k; log_time = k * dt_ns" },
    "run": { "type": "integer", "minimum": 0, "description": "run index i (the same as in the topic name)" },
    "x": { "type": "array", "items": { "type": "number" }, "description": "state, one entry per state, in the state's unit" },
    "y": { "type": "array", "items": { "type": "number" }, "description": "measurement y_k = H x_k + v_k; present at measurement epochs only" }
  },
  "required": ["t", "step", "run", "x"],
  "additionalProperties": false
}"#;

/// `/checkpoints/joint`.
pub const JOINT_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.JointMoments",
  "description": "Sample mean and unbiased sample covariance of the stacked state [x(k_1); x(k_2); ...; x(k_C)] over several checkpoints, for the joint-in-time test.",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "time of the last checkpoint of the set [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "step of the last checkpoint of the set; log_time = step * dt_ns" },
    "runs": { "type": "integer", "minimum": 0, "description": "number of runs in the sample" },
    "steps": { "type": "array", "items": { "type": "integer", "minimum": 0 }, "description": "the C checkpoint steps, in stacking order" },
    "mean": { "type": "array", "items": { "type": "number" }, "description": "stacked sample mean, C*n entries: mean[c*n + i] is state i at steps[c]" },
    "cov": { "type": "array", "items": { "type": "number" }, "description": "stacked sample covariance, (C*n)^2 entries, row-major" }
  },
  "required": ["t", "step", "runs", "steps", "mean", "cov"],
  "additionalProperties": false
}"#;

/// `/checkpoints/samples`.
pub const SAMPLES_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.CheckpointSample",
  "description": "Raw (unwhitened) states of a block of consecutive runs at one checkpoint: part of the bounded sample of the first min(N, sample cap) runs that the normality test uses.",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "checkpoint time [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "checkpoint step; log_time = step * dt_ns" },
    "first_run": { "type": "integer", "minimum": 0, "description": "index of the first run in this block" },
    "runs": { "type": "integer", "minimum": 1, "description": "number of runs in this block" },
    "x": { "type": "array", "items": { "type": "number" }, "description": "states, runs*n entries, row-major: x[r*n + i] is state i of run first_run + r" }
  },
  "required": ["t", "step", "first_run", "runs", "x"],
  "additionalProperties": false
}"#;

/// `/acceptance/results`.
pub const ACCEPTANCE_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.AcceptanceResult",
  "description": "One statistical acceptance test at its checkpoint.",
  "type": "object",
  "properties": {
    "test": { "type": "string", "description": "test name" },
    "state": { "type": "integer", "minimum": -1, "description": "state index (measurement component for the y_ tests), or -1 for a joint test" },
    "step": { "type": "integer", "minimum": 0, "description": "checkpoint step (the last one for a joint-in-time test); log_time = step * dt_ns" },
    "statistic": { "type": "number", "description": "test statistic" },
    "dof": { "type": "number", "description": "degrees of freedom of the reference distribution (0 where none)" },
    "p_value": { "type": "number", "minimum": 0, "maximum": 1, "description": "unadjusted p-value" },
    "p_adjusted": { "type": "number", "minimum": 0, "maximum": 1, "description": "Holm-adjusted p-value, compared with the family-wise alpha" },
    "passed": { "type": "boolean", "description": "true when the test does not reject" }
  },
  "required": ["test", "state", "step", "statistic", "dof", "p_value", "p_adjusted", "passed"],
  "additionalProperties": false
}"#;

/// `/filter/<f>/nees` and `/filter/<f>/nis`.
pub const FILTER_STATISTIC_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.FilterStatistic",
  "description": "A design filter's NEES (at a checkpoint) or NIS (at a checkpoint that is a measurement epoch) over the ensemble, against chi-square with runs * dof degrees of freedom, two-sided.",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "epoch time [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "epoch index k; log_time = k * dt_ns" },
    "runs": { "type": "integer", "minimum": 0, "description": "number of runs" },
    "mean_nees": { "type": "number", "minimum": 0, "description": "mean over the runs of e' P^-1 e (the nees topic)" },
    "mean_nis": { "type": "number", "minimum": 0, "description": "mean over the runs of nu' S^-1 nu (the nis topic)" },
    "dof": { "type": "integer", "minimum": 1, "description": "degrees of freedom per run: design states (nees) or channels processed (nis)" },
    "p_value": { "type": "number", "minimum": 0, "maximum": 1, "description": "two-sided p-value of the sum against chi-square(runs * dof)" }
  },
  "required": ["t", "step", "runs", "dof", "p_value"],
  "additionalProperties": false
}"#;

/// `/filter/<f>/runs/<i>/error`.
pub const FILTER_RUN_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "truthsim.FilterRun",
  "description": "A design filter on one kept run at one epoch: its estimate x_hat and its estimation error e = T x - x_hat (posterior at measurement epochs).",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "epoch time [s]" },
    "step": { "type": "integer", "minimum": 0, "description": "epoch index k; log_time = k * dt_ns" },
    "run": { "type": "integer", "minimum": 0, "description": "run index i" },
    "x_hat": { "type": "array", "items": { "type": "number" }, "description": "the estimate, one entry per design state" },
    "e": { "type": "array", "items": { "type": "number" }, "description": "the estimation error T x - x_hat, one entry per design state" }
  },
  "required": ["t", "step", "run", "x_hat", "e"],
  "additionalProperties": false
}"#;

/// Every schema with its name, in a fixed order (used by tests and docs).
pub const ALL: [(&str, &str); 7] = [
    (SCHEMA_MOMENTS, MOMENTS_JSON),
    (SCHEMA_RUN_STATE, RUN_STATE_JSON),
    (SCHEMA_JOINT, JOINT_JSON),
    (SCHEMA_SAMPLES, SAMPLES_JSON),
    (SCHEMA_ACCEPTANCE, ACCEPTANCE_JSON),
    (SCHEMA_FILTER_STATISTIC, FILTER_STATISTIC_JSON),
    (SCHEMA_FILTER_RUN, FILTER_RUN_JSON),
];

/// The schema text for a schema name.
pub fn schema_text(name: &str) -> Option<&'static str> {
    ALL.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_are_objects_with_their_names() {
        for (name, text) in ALL {
            let v: serde_json::Value = serde_json::from_str(text).expect(name);
            assert_eq!(v["type"], "object", "{name}");
            assert_eq!(v["title"], name);
            let props = v["properties"].as_object().unwrap();
            for r in v["required"].as_array().unwrap() {
                assert!(props.contains_key(r.as_str().unwrap()), "{name}: {r}");
            }
        }
    }

    #[test]
    fn run_topics_round_trip() {
        for i in [0u64, 1, 9, 10, 12345] {
            assert_eq!(parse_run_topic(&run_topic(i)), Some(i));
        }
        for bad in [
            "/runs//state",
            "/runs/07/state",
            "/runs/x/state",
            "/runs/1/states",
        ] {
            assert_eq!(parse_run_topic(bad), None, "{bad}");
        }
    }
}
