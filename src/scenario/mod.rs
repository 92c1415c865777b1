//! Scenario files: TOML → raw scenario (serde, mirrors the file) → validated [`Scenario`].
//!
//! Owns the scenario format (`docs/scenario-format.md`): loading a file or a built-in scenario,
//! reporting every problem as an [`InputError`] with the file and the key path
//! (`model.blocks[2].tau_s: must be > 0, got -1`), assembling building blocks into a
//! [`LinearModel`], and keeping the exact source text plus every file it references so a log can
//! carry them and `check` can rebuild the scenario from a log alone.
//!
//! It must not discretize, simulate or test: a `Scenario` is data. It never panics on input
//! (fuzzed in `tests/scenarios.rs`).
//!
//! Submodules: `raw` (serde structs, unknown keys denied), `build` (validation and unit
//! conversion), `keypath` (byte span of a TOML error → key path).

mod build;
mod keypath;
mod raw;

use std::path::Path;

use crate::discrete::QdMethod;
use crate::error::InputError;
use crate::model::{LinearModel, TimeGrid};
use serde::Deserialize;

pub use build::{CsvTable, default_record_every, parse_csv};

/// The `[ensemble]` table: how many runs, under which seed, how many kept.
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleSpec {
    /// Number of runs N (≥ 2).
    pub runs: u64,
    /// Master seed of every random stream.
    pub seed: u64,
    /// Runs 0 … keep_runs−1 keep their trajectories (≤ runs).
    pub keep_runs: usize,
}

/// The `[acceptance]` table: α and the steps of the tests. Epochs are step indices k
/// (t_k = k·dt).
#[derive(Debug, Clone, PartialEq)]
pub struct AcceptanceSpec {
    /// Family-wise false-alarm rate, 0 < α < 1 (default 0.01).
    pub alpha: f64,
    /// Checkpoint steps, strictly increasing, within 0..=steps; `None`: the acceptance module's
    /// default spread.
    pub checkpoints: Option<Vec<usize>>,
    /// Steps of the joint-in-time covariance test (≥ 2, a subset of `checkpoints` when those are
    /// given); `None`: the acceptance module's default.
    pub joint: Option<Vec<usize>>,
    /// Steps of the normality test (a subset of `checkpoints` when given); `None`: default
    /// (the first checkpoints).
    pub normality: Option<Vec<usize>>,
}

impl Default for AcceptanceSpec {
    fn default() -> Self {
        AcceptanceSpec {
            alpha: 0.01,
            checkpoints: None,
            joint: None,
            normality: None,
        }
    }
}

/// Distribution of the simulated unit noise draws (a mutation may swap it): the engine's.
pub use crate::engine::NoiseDistribution;

/// `[mutation]`: deliberate errors applied to the *simulated* side only (the analytic side and
/// the acceptance tests keep the scenario's correct model), for must-fail variants.
#[derive(Debug, Clone, PartialEq)]
pub struct Mutation {
    /// What is wrong with the simulated side, in words (logged and reported).
    pub description: String,
    /// Simulate with this Qd method instead of the exact one.
    pub qd_method: Option<QdMethod>,
    /// Multiply every simulated Qd by this factor (> 0; 1 = unchanged).
    pub qd_scale: f64,
    /// Drop the off-diagonal terms of the simulated Qd (the "missing cross-covariance" bug).
    pub qd_diagonal: bool,
    /// Apply a white-noise density as a per-sample σ (σ_k = √Q instead of √(Q·dt) scaling):
    /// the "wrong dt scaling" bug.
    pub noise_per_sample: bool,
    /// Draw the simulated noise from this distribution (unit variance) instead of the normal.
    pub distribution: NoiseDistribution,
}

impl Mutation {
    /// True when the mutation would change nothing.
    pub fn is_identity(&self) -> bool {
        !self.changes_discretization() && self.distribution == NoiseDistribution::Normal
    }

    /// Whether the simulated side needs its own Φ/Qd/L (anything but the noise distribution).
    pub fn changes_discretization(&self) -> bool {
        !matches!(self.qd_method, None | Some(QdMethod::Exact))
            || self.qd_scale != 1.0
            || self.qd_diagonal
            || self.noise_per_sample
    }
}

/// Where a scenario came from, with everything needed to rebuild it.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioSource {
    /// The exact text of the scenario file.
    pub text: String,
    /// The path as given, or `builtin:<name>`.
    pub origin: String,
    /// Every file the scenario references (CSV profiles), by the name written in the scenario.
    pub attachments: Vec<(String, Vec<u8>)>,
}

/// A validated scenario: the model, its time grid and the run settings.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// `[scenario].name`.
    pub name: String,
    /// `[scenario].description`.
    pub description: String,
    /// The continuous model (F, G, Q, H, R, inputs, x̂₀, P₀), in SI units.
    pub model: LinearModel,
    /// The time grid: uniform step or explicit times.
    pub grid: TimeGrid,
    /// Moments are recorded every `record_every` steps (checkpoints always).
    pub record_every: usize,
    /// Steps between measurements (1 = every step).
    pub measurement_every: usize,
    /// `[ensemble]`: runs, seed, kept runs, noise.
    pub ensemble: EnsembleSpec,
    /// `[acceptance]`: α, the tests, their checkpoints.
    pub acceptance: AcceptanceSpec,
    /// `[mutation]`, for must-fail variants.
    pub mutation: Option<Mutation>,
    /// The value of one g used by unit conversions (m/s²).
    pub g_mps2: f64,
    /// Every unit conversion and derived value, one line each, e.g.
    /// `model.blocks[1].density = 4 deg/sqrt(hr) → 0.066667 deg/√s → PSD Q = 0.004444 deg²/s`.
    pub notes: Vec<String>,
    /// The text and files the scenario was built from.
    pub source: ScenarioSource,
    /// The `[[filter]]` design filters judged against the model (`docs/filters.md`).
    pub filters: Vec<crate::filter::FilterDesign>,
    record_every_explicit: bool,
    /// The time the model is defined up to (an `ins_ned` trajectory's end) and its key.
    defined_until: Option<(f64, String)>,
}

/// The built-in scenarios, compiled in so the binary works from any folder.
const BUILTINS: &[(&str, &str)] = &[
    (
        "random_constant",
        include_str!("../../scenarios/random_constant.toml"),
    ),
    (
        "random_walk",
        include_str!("../../scenarios/random_walk.toml"),
    ),
    (
        "gauss_markov",
        include_str!("../../scenarios/gauss_markov.toml"),
    ),
    (
        "gauss_markov_stationary",
        include_str!("../../scenarios/gauss_markov_stationary.toml"),
    ),
    (
        "gauss_markov2",
        include_str!("../../scenarios/gauss_markov2.toml"),
    ),
    (
        "double_integrator",
        include_str!("../../scenarios/double_integrator.toml"),
    ),
    ("schuler", include_str!("../../scenarios/schuler.toml")),
    (
        "ex4_16_accel_bias",
        include_str!("../../scenarios/ex4_16_accel_bias.toml"),
    ),
    (
        "ex4_17_rw_bias",
        include_str!("../../scenarios/ex4_17_rw_bias.toml"),
    ),
    (
        "ex4_18_ins_1d",
        include_str!("../../scenarios/ex4_18_ins_1d.toml"),
    ),
    (
        "ex4_18_raw",
        include_str!("../../scenarios/ex4_18_raw.toml"),
    ),
    (
        "known_input",
        include_str!("../../scenarios/known_input.toml"),
    ),
    (
        "ex4_20_block_triangular",
        include_str!("../../scenarios/ex4_20_block_triangular.toml"),
    ),
    (
        "gauss_markov_filter",
        include_str!("../../scenarios/gauss_markov_filter.toml"),
    ),
    (
        "double_integrator_tracking",
        include_str!("../../scenarios/double_integrator_tracking.toml"),
    ),
    (
        "ex4_18_filters",
        include_str!("../../scenarios/ex4_18_filters.toml"),
    ),
    (
        "ins_ned_stationary",
        include_str!("../../scenarios/ins_ned_stationary.toml"),
    ),
    (
        "ins_ned_flight",
        include_str!("../../scenarios/ins_ned_flight.toml"),
    ),
    (
        "ins_ned_gnss",
        include_str!("../../scenarios/ins_ned_gnss.toml"),
    ),
];

/// Files the built-in scenarios reference, by the name written in them.
const BUILTIN_FILES: &[(&str, &[u8])] = &[(
    "known_input_command.csv",
    include_bytes!("../../scenarios/known_input_command.csv"),
)];

const DEFAULT_SCENARIO: &str = "ex4_18_ins_1d";

/// Names and one-line descriptions of the built-in scenarios.
pub fn builtin_names() -> Vec<(String, String)> {
    BUILTINS
        .iter()
        .map(|(name, text)| {
            let d = toml::from_str::<toml::Table>(text)
                .ok()
                .and_then(|t| t.get("description")?.as_str().map(str::to_string))
                .unwrap_or_default();
            (name.to_string(), d)
        })
        .collect()
}

/// The exact text of a built-in scenario.
pub fn builtin_text(name: &str) -> Option<&'static str> {
    BUILTINS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

fn builtin_file(name: &str) -> Result<Vec<u8>, String> {
    BUILTIN_FILES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, b)| b.to_vec())
        .ok_or_else(|| format!("built-in file {name:?} does not exist"))
}

impl Scenario {
    /// The name of the default scenario (Example 4.18, the 1-D INS).
    pub fn default_name() -> &'static str {
        DEFAULT_SCENARIO
    }

    /// Loads `arg`: a path to a TOML file, or the name of a built-in scenario. An existing file
    /// wins over a built-in of the same name.
    pub fn load(arg: &str) -> Result<Scenario, InputError> {
        let path = Path::new(arg);
        if path.is_file() {
            return Scenario::from_file(path);
        }
        if path.exists() && builtin_text(arg).is_none() {
            // A directory, a device, a FIFO: say what it is instead of "no such file".
            let reason = crate::files::check_regular(path, crate::files::MAX_TEXT_BYTES)
                .err()
                .unwrap_or_else(|| "cannot be read".into());
            return Err(InputError {
                file: arg.to_string(),
                key: String::new(),
                reason: format!("the scenario file {reason}"),
            });
        }
        if let Some(text) = builtin_text(arg) {
            return Scenario::from_str(text, &format!("builtin:{arg}"), &builtin_file);
        }
        let looks_like_path = arg.ends_with(".toml") || arg.contains('/') || arg.contains('\\');
        let names: Vec<&str> = BUILTINS.iter().map(|(n, _)| *n).collect();
        Err(InputError {
            file: arg.to_string(),
            key: String::new(),
            reason: if looks_like_path {
                "no such scenario file".to_string()
            } else {
                format!(
                    "no scenario file or built-in scenario of this name (built-ins: {})",
                    names.join(", ")
                )
            },
        })
    }

    /// Reads a scenario file; referenced files are resolved relative to its folder.
    pub fn from_file(path: &Path) -> Result<Scenario, InputError> {
        let origin = path.display().to_string();
        let bytes =
            crate::files::read_regular(path, crate::files::MAX_TEXT_BYTES).map_err(|e| {
                InputError {
                    file: origin.clone(),
                    key: String::new(),
                    reason: format!("the scenario file {e}"),
                }
            })?;
        let text = String::from_utf8(bytes).map_err(|_| InputError {
            file: origin.clone(),
            key: String::new(),
            reason: "the scenario file is not UTF-8 text".into(),
        })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        // Only files inside the scenario's folder, only regular files, bounded in size.
        let resolve = |name: &str| -> Result<Vec<u8>, String> {
            let p = crate::files::inside(&base, name)?;
            crate::files::read_regular(&p, crate::files::MAX_TEXT_BYTES)
                .map_err(|e| format!("{name:?} {e}"))
        };
        Scenario::from_str(&text, &origin, &resolve)
    }

    /// Parses and validates scenario text. `origin` names it in errors (a path, or
    /// `builtin:<name>`); `resolve` reads a referenced file by the name written in the scenario.
    pub fn from_str(
        text: &str,
        origin: &str,
        resolve: &dyn Fn(&str) -> Result<Vec<u8>, String>,
    ) -> Result<Scenario, InputError> {
        let raw = parse_raw(text).map_err(|e| e.in_file(origin))?;
        let b = build::build(raw, resolve).map_err(|e| e.in_file(origin))?;
        let record_every_explicit = b.record_every.is_some();
        let record_every = b
            .record_every
            .unwrap_or_else(|| default_record_every(b.grid.steps()));
        Ok(Scenario {
            name: b.name,
            description: b.description,
            model: b.model,
            grid: b.grid,
            record_every,
            measurement_every: b.measurement_every,
            ensemble: b.ensemble,
            acceptance: b.acceptance,
            mutation: b.mutation,
            g_mps2: b.g_mps2,
            notes: b.notes,
            source: ScenarioSource {
                text: text.to_string(),
                origin: origin.to_string(),
                attachments: b.attachments,
            },
            filters: b.filters,
            record_every_explicit,
            defined_until: b.defined_until,
        })
    }

    /// A scenario around a model built in Rust: `runs` runs under `seed` on `grid`, recorded at
    /// the default cadence, measured every step, the default acceptance design and α, no kept
    /// runs. It has no scenario text, so a log of it carries none (check it with `--against`).
    ///
    /// # Errors
    /// Fewer than two runs.
    pub fn from_model(
        name: &str,
        model: LinearModel,
        grid: TimeGrid,
        runs: u64,
        seed: u64,
    ) -> Result<Scenario, InputError> {
        crate::engine::runner::check_runs(runs)
            .map_err(|reason| InputError::at("ensemble.runs", reason))?;
        Ok(Scenario {
            name: name.to_string(),
            description: String::new(),
            record_every: default_record_every(grid.steps()),
            model,
            grid,
            measurement_every: 1,
            ensemble: EnsembleSpec {
                runs,
                seed,
                keep_runs: 0,
            },
            acceptance: AcceptanceSpec::default(),
            mutation: None,
            g_mps2: crate::units::STANDARD_GRAVITY_MPS2,
            notes: Vec::new(),
            source: ScenarioSource {
                text: String::new(),
                origin: format!("rust:{name}"),
                attachments: Vec::new(),
            },
            filters: Vec::new(),
            record_every_explicit: false,
            defined_until: None,
        })
    }

    /// Rebuilds a scenario from its text and the files attached with it (e.g. from an MCAP log:
    /// `scenario.toml` plus its CSV profiles).
    pub fn parse_with_attachments(
        text: &str,
        origin: &str,
        attachments: &[(String, Vec<u8>)],
    ) -> Result<Scenario, InputError> {
        let resolve = |name: &str| -> Result<Vec<u8>, String> {
            attachments
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, b)| b.clone())
                .ok_or_else(|| format!("the referenced file {name:?} is not attached"))
        };
        Scenario::from_str(text, origin, &resolve)
    }

    /// The same scenario over another duration (`--duration`): the grid is rebuilt (same dt,
    /// evaluation rule and substeps), a default `record_every` is recomputed, and acceptance
    /// epochs beyond the new last step are dropped (each drop is noted).
    pub fn with_duration(&self, duration_s: f64) -> Result<Scenario, InputError> {
        if let Some((end, key)) = &self.defined_until
            && duration_s > end + 1e-9 * end.abs().max(1.0)
        {
            return Err(InputError::at(
                "--duration",
                format!(
                    "{duration_s} s is longer than the model: {key} ends at {end} s (lengthen it, e.g. its `duration`, or run shorter)"
                ),
            ));
        }
        let grid = self
            .grid
            .with_duration(duration_s)
            .map_err(|e| InputError {
                key: String::new(),
                reason: format!("--duration {duration_s}: {}", e.reason),
                ..e
            })?;
        let steps = grid.steps();
        let mut s = self.clone();
        let mut notes = Vec::new();
        let mut clip = |name: &str, v: &mut Option<Vec<usize>>, min_len: usize| {
            if let Some(list) = v {
                let before = list.len();
                list.retain(|&k| k <= steps);
                if list.len() != before {
                    notes.push(format!(
                        "--duration {duration_s}: dropped {} acceptance.{name} epochs beyond step {steps}",
                        before - list.len()
                    ));
                }
                if list.len() < min_len {
                    *v = None;
                }
            }
        };
        clip("checkpoints", &mut s.acceptance.checkpoints, 1);
        clip("joint", &mut s.acceptance.joint, 2);
        clip("normality", &mut s.acceptance.normality, 1);
        s.notes.extend(notes);
        if !s.record_every_explicit {
            s.record_every = default_record_every(steps);
        }
        s.grid = grid;
        Ok(s)
    }

    /// Whether `record_every` was set in the file (otherwise it is the default for the grid).
    pub fn record_every_is_explicit(&self) -> bool {
        self.record_every_explicit
    }
}

/// A built-in trajectory from the text of a table such as `{ kind = "turn", lat = "45 deg",
/// speed = "60 m/s", rate = "3 deg/s", duration = "120 s" }`, with the keys of an `ins_ned`
/// block's `trajectory` (`docs/scenario-format.md` §3.8.1); without a scenario, `duration` is
/// required (except for `flight`, whose legs give it). Errors name `trajectory.<key>`.
pub fn builtin_trajectory(table: &str) -> Result<crate::ins::Trajectory, InputError> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Wrapper {
        trajectory: raw::RawTrajectory,
    }
    let text = format!("trajectory = {table}");
    let w: Wrapper =
        toml::from_str(&text).map_err(|e| InputError::at("trajectory", one_line(e.message())))?;
    build::standalone_trajectory(&w.trajectory)
}

/// TOML text → raw scenario, with syntax errors located by line/column and serde errors by key.
fn parse_raw(text: &str) -> Result<raw::RawScenario, InputError> {
    let root = toml::de::DeTable::parse(text).map_err(|e| {
        let at = e
            .span()
            .map(|s| {
                let (l, c) = keypath::line_col(text, s.start);
                format!(" at line {l}, column {c}")
            })
            .unwrap_or_default();
        InputError::at(
            "",
            format!("TOML syntax error{at}: {}", one_line(e.message())),
        )
    })?;
    let tree = root.clone();
    raw::RawScenario::deserialize(toml::de::Deserializer::from(root)).map_err(|e| {
        let msg = one_line(e.message());
        let Some(span) = e.span() else {
            return InputError::at("", msg);
        };
        let (l, c) = keypath::line_col(text, span.start);
        let at = format!(" (line {l}, column {c})");
        let (key, at) = match missing_field(&msg) {
            // The span of a "missing field" error is the table that lacks it; the document
            // itself has no useful position.
            Some(field) => match keypath::table_path_with_span(tree.get_ref(), &span) {
                table if table.is_empty() => (field.to_string(), String::new()),
                table => (format!("{table}.{field}"), at),
            },
            None => (keypath::key_path_at(tree.get_ref(), span.start), at),
        };
        InputError::at(key, format!("{msg}{at}"))
    })
}

/// Error text on one line (the CLI prints one paragraph).
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `missing field `dt_s`` → `dt_s`.
fn missing_field(msg: &str) -> Option<&str> {
    let rest = msg.strip_prefix("missing field `")?;
    rest.split('`').next()
}
