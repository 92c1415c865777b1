//! `truthsim._truthsim`: the Python extension of truthsim, a thin skin over the library.
//!
//! Owns the crossing between Python and the Rust core, nothing more: arguments become the
//! library's values (a [`Scenario`], [`Overrides`], an [`Execution`], an array of samples),
//! the library's results become NumPy arrays and plain Python values, and its errors become
//! the Python exceptions `truthsim.InputError` (bad input, the CLI's exit-2 class, with the
//! same message and its key path) and `truthsim.Error` (everything else). Every long call runs
//! with the GIL released; an [`Observer`] re-acquires it briefly every [`SIGNAL_POLL`] to run
//! Python's signal handlers, so Ctrl-C stops a run the way the CLI's handler does and raises
//! `KeyboardInterrupt` (after the partial log is written, when there is one).
//!
//! The Python package around it (`python/truthsim/`) adds the pandas layout, the report and
//! log objects, docstrings and type stubs; `docs/python.md` is the user's guide.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray3};
use pyo3::exceptions::PyKeyboardInterrupt;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

use truthsim::discrete::QdMethod;
use truthsim::engine::{Execution, Flow, Observer};
use truthsim::error::{Error, InputError, NumericalError};
use truthsim::log::{RunLog, Status};
use truthsim::moments::Moments;
use truthsim::pipeline::{self, Design, Overrides, Prepared};
use truthsim::propagate::AnalyticPlan;
use truthsim::samples;
use truthsim::scenario::{self, Scenario};
use truthsim::{AcceptanceReport, Experiment};

/// The `truthsim` binary's allocator (src/main.rs says why), so that a run from Python costs
/// what the same run from the CLI does.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The exception classes, under their Python names.
mod exceptions {
    use pyo3::exceptions::PyException;

    pyo3::create_exception!(
        truthsim,
        Error,
        PyException,
        "Any failure of truthsim that is not bad input: a numerical failure, an I/O error (the \
         CLI's exit code 3)."
    );
    pyo3::create_exception!(
        truthsim,
        InputError,
        Error,
        "Bad input (the CLI's exit code 2): `str(e)` is the CLI's message; `e.key` the key \
         path (`model.states[0].tau_s`, or the argument, e.g. `runs`), `e.file` the file, \
         `e.reason` what is wrong."
    );
}

use exceptions::{Error as TruthsimError, InputError as TruthsimInputError};

/// How often a running call re-acquires the GIL to run Python's signal handlers.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// Stops the engine once a Python signal handler raised (Ctrl-C: `KeyboardInterrupt`), and
/// keeps that exception to raise when the call returns.
struct Signals {
    next: Instant,
    raised: Option<PyErr>,
}

impl Signals {
    fn new() -> Signals {
        Signals {
            next: Instant::now(),
            raised: None,
        }
    }

    fn poll(&mut self) -> Flow {
        if self.raised.is_some() {
            return Flow::Stop;
        }
        let now = Instant::now();
        if now < self.next {
            return Flow::Continue;
        }
        self.next = now + SIGNAL_POLL;
        match Python::attach(|py| py.check_signals()) {
            Ok(()) => Flow::Continue,
            Err(e) => {
                self.raised = Some(e);
                Flow::Stop
            }
        }
    }

    /// The exception of a stopped call: the one a signal handler raised.
    fn interrupted(&mut self) -> PyErr {
        self.raised
            .take()
            .unwrap_or_else(|| PyKeyboardInterrupt::new_err("interrupted"))
    }
}

impl Observer for Signals {
    fn on_start(&mut self, _total: u64) -> Flow {
        self.poll()
    }

    fn on_progress(&mut self, _done: u64, _total: u64) -> Flow {
        self.poll()
    }
}

/// The Python exception of a library error.
fn py_err(py: Python<'_>, e: Error) -> PyErr {
    match e {
        Error::Input(input) => input_err(py, input),
        Error::Interrupted => PyKeyboardInterrupt::new_err("interrupted"),
        other => TruthsimError::new_err(other.to_string()),
    }
}

/// `truthsim.InputError` with the CLI's message and the key, file and reason as attributes.
fn input_err(py: Python<'_>, e: InputError) -> PyErr {
    let err = TruthsimInputError::new_err(e.to_string());
    let value = err.value(py);
    for (name, v) in [("key", &e.key), ("file", &e.file), ("reason", &e.reason)] {
        if let Err(set) = value.setattr(name, v) {
            return set;
        }
    }
    err
}

/// A stopped call's exception, or the library's error.
fn stopped(py: Python<'_>, e: Error, signals: &mut Signals) -> PyErr {
    match e {
        Error::Interrupted => signals.interrupted(),
        other => py_err(py, other),
    }
}

/// The flags the CLI's refusals name, as the Python arguments they are here.
fn argument_key(mut e: InputError) -> InputError {
    let key = match e.key.as_str() {
        "--runs" => "runs",
        "--seed" => "seed",
        "--alpha" => "alpha",
        "--keep-runs" => "keep_runs",
        "--threads" => "threads",
        _ => return e,
    };
    e.key = key.to_string();
    e
}

fn argument_error(e: Error) -> Error {
    match e {
        Error::Input(input) => Error::Input(argument_key(input)),
        other => other,
    }
}

/// A scenario argument: a `Scenario`, or a built-in name or path to load.
fn scenario_arg(py: Python<'_>, arg: &Bound<'_, PyAny>) -> PyResult<Scenario> {
    if let Ok(s) = arg.cast::<PyScenario>() {
        return Ok(s.get().inner.clone());
    }
    let name: PathBuf = arg.extract()?;
    Scenario::load(&name.to_string_lossy()).map_err(|e| input_err(py, e))
}

fn array1<'py>(py: Python<'py>, v: Vec<f64>) -> Bound<'py, PyAny> {
    PyArray1::from_vec(py, v).into_any()
}

fn steps_array<'py>(py: Python<'py>, v: impl IntoIterator<Item = usize>) -> Bound<'py, PyAny> {
    PyArray1::from_vec(py, v.into_iter().map(|k| k as i64).collect()).into_any()
}

fn shape_error(e: impl std::fmt::Display) -> PyErr {
    TruthsimError::new_err(format!("internal error building an array: {e}"))
}

/// E rows of d values as an (E, d) array.
fn array2<'py>(py: Python<'py>, rows: usize, d: usize, v: Vec<f64>) -> PyResult<Bound<'py, PyAny>> {
    Ok(Array2::from_shape_vec((rows, d), v)
        .map_err(shape_error)?
        .into_pyarray(py)
        .into_any())
}

/// E matrices of d × d values (row-major) as an (E, d, d) array.
fn array3<'py>(
    py: Python<'py>,
    e: usize,
    d: usize,
    d2: usize,
    v: Vec<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    Ok(Array3::from_shape_vec((e, d, d2), v)
        .map_err(shape_error)?
        .into_pyarray(py)
        .into_any())
}

/// `{step, t, runs, mean, std, cov}` of a list of d-dimensional moments.
fn moments_dict<'py>(
    py: Python<'py>,
    list: &[Moments],
    d: usize,
    time: &dyn Fn(usize) -> f64,
) -> PyResult<Bound<'py, PyDict>> {
    let e = list.len();
    let out = PyDict::new(py);
    out.set_item("step", steps_array(py, list.iter().map(|m| m.step)))?;
    out.set_item("t", array1(py, list.iter().map(|m| time(m.step)).collect()))?;
    out.set_item(
        "runs",
        PyArray1::from_vec(py, list.iter().map(|m| m.runs as i64).collect()),
    )?;
    let mean: Vec<f64> = list.iter().flat_map(|m| m.mean.iter().copied()).collect();
    // The log's `std` is √diag(cov) (src/log/writer.rs), the same operation.
    let std: Vec<f64> = list
        .iter()
        .flat_map(|m| (0..d).map(|i| m.cov[i * d + i].sqrt()))
        .collect();
    let cov: Vec<f64> = list.iter().flat_map(|m| m.cov.iter().copied()).collect();
    out.set_item("mean", array2(py, e, d, mean)?)?;
    out.set_item("std", array2(py, e, d, std)?)?;
    out.set_item("cov", array3(py, e, d, d, cov)?)?;
    Ok(out)
}

/// The report as the Python `truthsim.Report` (a dict of `check --json`'s `"report"`).
fn report_object<'py>(
    py: Python<'py>,
    report: &AcceptanceReport,
    scenario: &str,
    runs: u64,
) -> PyResult<Bound<'py, PyAny>> {
    let value = serde_json::to_value(report).map_err(|e| {
        py_err(
            py,
            NumericalError::new(
                "the acceptance report",
                format!("cannot be written as JSON: {e}"),
            )
            .into(),
        )
    })?;
    if !all_finite(&value) {
        return Err(py_err(
            py,
            NumericalError::new(
                "the acceptance report",
                "holds a NaN or infinite number, which JSON cannot carry",
            )
            .into(),
        ));
    }
    let class = py.import("truthsim._report")?.getattr("Report")?;
    let table = Bound::new(py, ReportTable(report.clone()))?;
    class.call_method1("_from_json", (value.to_string(), table, scenario, runs))
}

/// The report behind a `truthsim.Report`, for its text table (made when asked for).
#[pyclass(name = "_ReportTable", module = "truthsim", frozen)]
struct ReportTable(AcceptanceReport);

#[pymethods]
impl ReportTable {
    /// The CLI's text table of the report.
    fn table(&self) -> String {
        self.0.table()
    }
}

/// Whether a JSON document holds no NaN/∞ (serde_json writes them as `null`), as `check
/// --json` requires.
fn all_finite(v: &serde_json::Value) -> bool {
    use serde_json::Value;
    match v {
        Value::Null => false,
        Value::Array(a) => a.iter().all(all_finite),
        Value::Object(o) => o.values().all(all_finite),
        _ => true,
    }
}

/// A validated scenario (`truthsim.Scenario`).
#[pyclass(name = "Scenario", module = "truthsim", frozen)]
struct PyScenario {
    inner: Scenario,
}

/// The analytic side of a scenario (`truthsim.Analytic`).
#[pyclass(name = "Analytic", module = "truthsim", frozen, get_all)]
struct PyAnalytic {
    /// The recorded steps k (E,).
    steps: Py<PyAny>,
    /// t_k in seconds (E,).
    times: Py<PyAny>,
    /// μ_k (E, n).
    mean: Py<PyAny>,
    /// P_k (E, n, n).
    cov: Py<PyAny>,
    /// Φ of the first step (n, n).
    phi: Py<PyAny>,
    /// Qd of the first step (n, n).
    qd: Py<PyAny>,
    /// The state names.
    states: Vec<String>,
    /// How the model was discretized.
    discretization: String,
}

#[pymethods]
impl PyAnalytic {
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let e = self.times.bind(py).len()?;
        Ok(format!(
            "<truthsim.Analytic: {e} epochs of {:?}>",
            self.states
        ))
    }
}

/// What `Scenario.run` produced (`truthsim.RunResult`).
#[pyclass(name = "RunResult", module = "truthsim", frozen, get_all)]
struct PyRunResult {
    /// The recorded steps k (E,).
    steps: Py<PyAny>,
    /// t_k in seconds (E,).
    times: Py<PyAny>,
    /// Sample mean (E, n).
    mean: Py<PyAny>,
    /// Unbiased sample covariance (E, n, n).
    cov: Py<PyAny>,
    /// The acceptance report (`truthsim.Report`).
    report: Py<PyAny>,
    /// Whether the acceptance tests accepted the ensemble.
    accepted: bool,
    /// Runs in the ensemble.
    runs: u64,
    /// The master seed.
    seed: u64,
    /// The log file written, or None.
    log: Option<String>,
    /// The kept runs' states (keep, K + 1, n) of a run without a log, else None.
    kept: Option<Py<PyAny>>,
    /// The design filters' verdicts, as `check --json`'s `"filters"` (empty without
    /// `[[filter]]`).
    filters: Py<PyAny>,
}

/// The filters' verdicts as Python data (the JSON of `check --json`'s `"filters"`).
fn filters_object(
    py: Python<'_>,
    s: &Scenario,
    verdicts: &[pipeline::FilterVerdicts],
) -> PyResult<Py<PyAny>> {
    let text = pipeline::filters_json(&s.filters, verdicts).to_string();
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}

#[pymethods]
impl PyRunResult {
    fn __repr__(&self) -> String {
        format!(
            "<truthsim.RunResult: {} runs, seed {}, {}>",
            self.runs,
            self.seed,
            if self.accepted {
                "ACCEPTED"
            } else {
                "REJECTED"
            }
        )
    }
}

#[pymethods]
impl PyScenario {
    /// A built-in scenario by name, or a scenario file by path.
    #[staticmethod]
    fn load(py: Python<'_>, name_or_path: PathBuf) -> PyResult<PyScenario> {
        let inner =
            Scenario::load(&name_or_path.to_string_lossy()).map_err(|e| input_err(py, e))?;
        Ok(PyScenario { inner })
    }

    /// A scenario from its TOML text; files it references are read relative to `base_dir`
    /// (default: the working directory); `origin` names it in error messages.
    #[staticmethod]
    #[pyo3(signature = (text, origin = "<string>", base_dir = None))]
    fn from_toml(
        py: Python<'_>,
        text: &str,
        origin: &str,
        base_dir: Option<PathBuf>,
    ) -> PyResult<PyScenario> {
        let base = base_dir.unwrap_or_default();
        let resolve = |name: &str| -> Result<Vec<u8>, String> {
            std::fs::read(base.join(name)).map_err(|e| format!("cannot read {name:?}: {e}"))
        };
        let inner = Scenario::from_str(text, origin, &resolve).map_err(|e| input_err(py, e))?;
        Ok(PyScenario { inner })
    }

    /// The built-in scenarios: name → description, in `truthsim scenarios` order.
    #[staticmethod]
    fn builtins(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
        let out = PyDict::new(py);
        for (name, description) in scenario::builtin_names() {
            out.set_item(name, description)?;
        }
        Ok(out)
    }

    /// The scenario's name.
    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }

    /// Its description.
    #[getter]
    fn description(&self) -> &str {
        &self.inner.description
    }

    /// The state names, in order.
    #[getter]
    fn states(&self) -> Vec<String> {
        self.inner.model.state_names()
    }

    /// The state units, in order.
    #[getter]
    fn units(&self) -> Vec<String> {
        self.inner
            .model
            .states()
            .iter()
            .map(|s| s.unit.clone())
            .collect()
    }

    /// The measurement components (empty without a measurement model).
    #[getter]
    fn measurements(&self) -> Vec<String> {
        self.inner.model.measurement_names().to_vec()
    }

    /// The step dt in seconds.
    #[getter]
    fn dt(&self) -> f64 {
        self.inner.grid.dt_s()
    }

    /// The number of steps K (epochs 0 … K).
    #[getter]
    fn steps(&self) -> usize {
        self.inner.grid.steps()
    }

    /// K · dt in seconds.
    #[getter]
    fn duration(&self) -> f64 {
        self.inner.grid.duration_s()
    }

    /// Runs of the ensemble.
    #[getter]
    fn runs(&self) -> u64 {
        self.inner.ensemble.runs
    }

    /// The master seed.
    #[getter]
    fn seed(&self) -> u64 {
        self.inner.ensemble.seed
    }

    /// Moments are recorded every this many steps.
    #[getter]
    fn record_every(&self) -> usize {
        self.inner.record_every
    }

    /// The family-wise α of the acceptance tests.
    #[getter]
    fn alpha(&self) -> f64 {
        self.inner.acceptance.alpha
    }

    /// The acceptance checkpoints: the steps samples must cover for `check_samples`.
    #[getter]
    fn checkpoints(&self) -> Vec<usize> {
        Design::of(&self.inner).checkpoints
    }

    /// The scenario's TOML text.
    #[getter]
    fn toml(&self) -> &str {
        &self.inner.source.text
    }

    fn __repr__(&self) -> String {
        format!(
            "<truthsim.Scenario {:?}: {} states, {} steps of {} s, {} runs>",
            self.inner.name,
            self.inner.model.n(),
            self.inner.grid.steps(),
            self.inner.grid.dt_s(),
            self.inner.ensemble.runs
        )
    }

    /// The analytic mean and covariance over the recorded epochs (`truthsim analytic --json`).
    #[pyo3(signature = (qd = "exact"))]
    fn analytic(&self, py: Python<'_>, qd: &str) -> PyResult<PyAnalytic> {
        let method = QdMethod::parse(qd).ok_or_else(|| {
            input_err(
                py,
                InputError::at(
                    "qd",
                    format!("must be exact, taylor or first-order, got {qd:?}"),
                ),
            )
        })?;
        let s = &self.inner;
        // The plan of `truthsim analytic --json` (src/commands.rs `analytic`).
        let mut checkpoints = vec![0];
        checkpoints.extend(Design::of(s).checkpoints);
        let plan = AnalyticPlan {
            record_every: s.record_every.max(1),
            checkpoints,
            ..AnalyticPlan::default()
        };
        let mut signals = Signals::new();
        let mut recorded: Vec<Moments> = Vec::new();
        let walk = py
            .detach(|| {
                pipeline::walk_analytic(
                    s,
                    method,
                    plan,
                    &mut |k, mean, cov| {
                        recorded.push(Moments {
                            step: k,
                            runs: 0,
                            mean: mean.to_vec(),
                            cov: cov.to_vec(),
                        })
                    },
                    &mut signals,
                )
            })
            .map_err(|e| stopped(py, e, &mut signals))?;
        let n = s.model.n();
        let d = moments_dict(py, &recorded, n, &|k| s.grid.time(k))?;
        let get = |key: &str| -> PyResult<Py<PyAny>> {
            Ok(d.get_item(key)?.expect("a moments field").unbind())
        };
        Ok(PyAnalytic {
            steps: get("step")?,
            times: get("t")?,
            mean: get("mean")?,
            cov: get("cov")?,
            phi: array2(py, n, n, walk.first.phi)?.unbind(),
            qd: array2(py, n, n, walk.first.qd)?.unbind(),
            states: s.model.state_names(),
            discretization: walk.report.description,
        })
    }

    /// Simulates the ensemble and tests it (`truthsim run`); see the stub for the arguments.
    #[pyo3(signature = (runs = None, seed = None, threads = None, out = None, keep_runs = None, alpha = None))]
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        py: Python<'_>,
        runs: Option<u64>,
        seed: Option<u64>,
        threads: Option<usize>,
        out: Option<PathBuf>,
        keep_runs: Option<usize>,
        alpha: Option<f64>,
    ) -> PyResult<PyRunResult> {
        let overrides = Overrides {
            runs,
            seed,
            duration_s: None,
            keep_runs,
            alpha,
        };
        let s = overrides
            .apply(&self.inner)
            .map_err(|e| input_err(py, argument_key(e)))?;
        let execution = pipeline::execution(threads).map_err(|e| input_err(py, argument_key(e)))?;
        let from_argument = keep_runs.is_some();
        if out.is_none() {
            // The kept runs are collected in memory (with a log they stream to it).
            pipeline::check_kept_memory(&s, from_argument)
                .map_err(|e| py_err(py, argument_error(e)))?;
        }
        let mut signals = Signals::new();
        match out {
            Some(out) => run_logged(py, s, execution, out, from_argument, &mut signals),
            None => run_in_memory(py, s, execution, &mut signals),
        }
    }
}

/// The recorded ensemble moments as (steps, times, mean, cov).
type MomentArrays = (Py<PyAny>, Py<PyAny>, Py<PyAny>, Py<PyAny>);

fn moment_arrays(py: Python<'_>, s: &Scenario, epochs: &[Moments]) -> PyResult<MomentArrays> {
    let d = moments_dict(py, epochs, s.model.n(), &|k| s.grid.time(k))?;
    let get = |key: &str| -> PyResult<Py<PyAny>> {
        Ok(d.get_item(key)?.expect("a moments field").unbind())
    };
    Ok((get("step")?, get("t")?, get("mean")?, get("cov")?))
}

/// `run(out=None)`: the library's [`Experiment`], nothing written.
fn run_in_memory(
    py: Python<'_>,
    s: Scenario,
    execution: Execution,
    signals: &mut Signals,
) -> PyResult<PyRunResult> {
    let outcome = py
        .detach(|| {
            Experiment::new(s)
                .map(|e| e.with_execution(execution))
                .and_then(|e| {
                    let outcome = e.run_with(signals)?;
                    Ok((e, outcome))
                })
        })
        .map_err(|e| stopped(py, argument_error(e), signals))?;
    let (experiment, outcome) = outcome;
    let s = experiment.scenario();
    let ens = &outcome.ensemble;
    let (steps, times, mean, cov) = moment_arrays(py, s, &ens.epochs)?;
    let n = s.model.n();
    let kept = if ens.kept.is_empty() {
        None
    } else {
        let rows = s.grid.steps() + 1;
        let x: Vec<f64> = ens.kept.iter().flat_map(|k| k.x.iter().copied()).collect();
        Some(array3(py, ens.kept.len(), rows, n, x)?.unbind())
    };
    Ok(PyRunResult {
        steps,
        times,
        mean,
        cov,
        report: report_object(py, &outcome.report, &s.name, ens.runs_completed)?.unbind(),
        accepted: outcome.report.accepted(),
        runs: ens.runs_completed,
        seed: s.ensemble.seed,
        log: None,
        kept,
        filters: filters_object(py, s, &outcome.filters)?,
    })
}

/// `run(out=…)`: the CLI's logged run ([`Prepared::run_to_log`]), the same log.
fn run_logged(
    py: Python<'_>,
    s: Scenario,
    execution: Execution,
    out: PathBuf,
    keep_from_argument: bool,
    signals: &mut Signals,
) -> PyResult<PyRunResult> {
    pipeline::check_kept_runs(&s, keep_from_argument).map_err(|e| py_err(py, argument_error(e)))?;
    let done = py
        .detach(|| {
            let prepared = Prepared::new(s)?;
            let (run, written) = prepared.run_to_log(&out, execution, signals, true)?;
            Ok::<_, Error>((prepared, run, written))
        })
        .map_err(|e| stopped(py, e, signals))?;
    let (prepared, run, written) = done;
    let s = &prepared.scenario;
    let ens = &run.ensemble;
    if ens.interrupted {
        let steps = if ens.steps_completed < s.grid.steps() {
            format!(
                " over steps 0..={} of {}",
                ens.steps_completed,
                s.grid.steps()
            )
        } else {
            String::new()
        };
        // The CLI's message, on Python's stderr.
        let message = format!(
            "interrupted: {} of {} runs finished{steps}; partial log (status `interrupted`) \
             written to {}\n",
            ens.runs_completed,
            ens.runs_requested,
            written.display()
        );
        let _ = py
            .import("sys")
            .and_then(|sys| sys.getattr("stderr"))
            .and_then(|err| err.call_method1("write", (message,)));
        return Err(signals.interrupted());
    }
    let report = run
        .report
        .as_ref()
        .ok_or_else(|| TruthsimError::new_err("a complete run without its acceptance report"))?;
    let (steps, times, mean, cov) = moment_arrays(py, s, &ens.epochs)?;
    Ok(PyRunResult {
        steps,
        times,
        mean,
        cov,
        report: report_object(py, report, &s.name, ens.runs_completed)?.unbind(),
        accepted: report.accepted(),
        runs: ens.runs_completed,
        seed: s.ensemble.seed,
        log: Some(written.display().to_string()),
        kept: None,
        filters: filters_object(py, s, &run.filters)?,
    })
}

/// `check_samples` on a C-contiguous float64 array (runs, E, n) whose slices are at `steps`.
#[pyfunction]
#[pyo3(signature = (x, scenario, steps, alpha = None))]
fn check_array<'py>(
    py: Python<'py>,
    x: PyReadonlyArray3<'py, f64>,
    scenario: &Bound<'py, PyAny>,
    steps: Vec<usize>,
    alpha: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let s = scenario_arg(py, scenario)?;
    let alpha = match alpha {
        Some(a) => {
            pipeline::check_alpha(a).map_err(|r| input_err(py, InputError::at("alpha", r)))?
        }
        None => s.acceptance.alpha,
    };
    let (runs, e, n) = x.as_array().dim();
    if e != steps.len() {
        return Err(input_err(
            py,
            InputError::at(
                "steps",
                format!(
                    "names {} steps, x has {e} along its second axis",
                    steps.len()
                ),
            ),
        ));
    }
    if n != s.model.n() {
        return Err(input_err(
            py,
            InputError::at(
                "x",
                format!(
                    "has {n} states along its last axis, the scenario has {} ({:?})",
                    s.model.n(),
                    s.model.state_names()
                ),
            ),
        ));
    }
    let values = x
        .as_slice()
        .map_err(|e| TruthsimError::new_err(format!("x must be C-contiguous: {e}")))?;
    let name = s.name.clone();
    let done = py.detach(|| {
        let prepared = Prepared::new(s)?;
        let design = Design::of(&prepared.scenario);
        let read = samples::from_array(
            &prepared.scenario,
            &design.checkpoints,
            values,
            runs,
            &steps,
        )?;
        let report = samples::evaluate(&prepared, &design, &read, alpha)?;
        Ok::<_, Error>((report, read.evidence.runs))
    });
    let (report, runs) = done.map_err(|e| py_err(py, e))?;
    report_object(py, &report, &name, runs)
}

/// A truthsim log as plain Python values and NumPy arrays, for `truthsim.read_log`.
#[pyfunction]
fn read_log_raw(py: Python<'_>, path: PathBuf) -> PyResult<Bound<'_, PyDict>> {
    let log = py
        .detach(|| RunLog::open(&path))
        .map_err(|e| input_err(py, e))?;
    let c = &log.config;
    let (n, m) = (c.n(), c.m());
    let time = |k: usize| c.time(k as u64);
    let out = PyDict::new(py);
    out.set_item("path", &log.path)?;
    out.set_item("status", log.status.as_str())?;
    out.set_item("runs_completed", log.runs_completed)?;
    out.set_item("steps_completed", log.steps_completed)?;

    let config = PyDict::new(py);
    config.set_item("version", &c.version)?;
    config.set_item("scenario", &c.scenario)?;
    config.set_item("seed", c.seed)?;
    config.set_item("runs", c.runs)?;
    config.set_item("dt_s", c.dt_s)?;
    config.set_item("dt_ns", c.dt_ns)?;
    config.set_item("steps", c.steps)?;
    config.set_item("duration_s", c.duration_s())?;
    config.set_item("states", &c.states)?;
    config.set_item("units", &c.units)?;
    config.set_item("measurements", &c.measurements)?;
    config.set_item("measurement_every", c.measurement_every)?;
    config.set_item("qd_method", &c.qd_method)?;
    config.set_item("rng", &c.rng)?;
    config.set_item("record_every", c.record_every)?;
    config.set_item("checkpoints", &c.checkpoints)?;
    config.set_item("joint_checkpoints", &c.joint_checkpoints)?;
    config.set_item("keep_runs", c.keep_runs)?;
    config.set_item("sample_runs", c.sample_runs)?;
    for (k, v) in &c.extra {
        config.set_item(k, v)?;
    }
    out.set_item("config", config)?;

    match &log.acceptance_summary {
        Some(a) => {
            let summary = PyDict::new(py);
            summary.set_item("verdict", &a.verdict)?;
            summary.set_item("alpha", a.alpha)?;
            summary.set_item("tests", a.tests)?;
            summary.set_item("rejected", a.rejected)?;
            for (k, v) in &a.extra {
                summary.set_item(k, v)?;
            }
            out.set_item("verdict", &a.verdict)?;
            out.set_item("acceptance", summary)?;
        }
        None => {
            out.set_item("verdict", py.None())?;
            out.set_item("acceptance", py.None())?;
        }
    }

    let topics = PyDict::new(py);
    for (topic, list, d) in [
        ("/analytic/moments", &log.analytic, n),
        ("/ensemble/moments", &log.ensemble, n),
        ("/measurements/moments", &log.measurements, m),
        ("/checkpoints/moments", &log.checkpoints, n),
    ] {
        if !list.is_empty() {
            topics.set_item(topic, moments_dict(py, list, d, &time)?)?;
        }
    }
    if !log.joint.is_empty() {
        let sets = PyList::empty(py);
        for j in &log.joint {
            let set = PyDict::new(py);
            let last = j.steps.last().copied().unwrap_or(0);
            let dim = j.mean.len();
            set.set_item("step", last)?;
            set.set_item("t", time(last))?;
            set.set_item("runs", j.runs)?;
            set.set_item("steps", steps_array(py, j.steps.iter().copied()))?;
            set.set_item("mean", array1(py, j.mean.clone()))?;
            set.set_item("cov", array2(py, dim, dim, j.cov.clone())?)?;
            sets.append(set)?;
        }
        topics.set_item("/checkpoints/joint", sets)?;
    }
    if let Some(first) = log.samples.first()
        && log.samples.iter().all(|s| s.runs == first.runs)
    {
        let set = PyDict::new(py);
        let steps: Vec<usize> = log.samples.iter().map(|s| s.step as usize).collect();
        set.set_item("step", steps_array(py, steps.iter().copied()))?;
        set.set_item("t", array1(py, steps.iter().map(|&k| time(k)).collect()))?;
        set.set_item("runs", first.runs)?;
        let x: Vec<f64> = log
            .samples
            .iter()
            .flat_map(|s| s.x.iter().copied())
            .collect();
        set.set_item(
            "x",
            array3(py, log.samples.len(), first.runs as usize, n, x)?,
        )?;
        topics.set_item("/checkpoints/samples", set)?;
    }
    for run in &log.runs {
        let set = PyDict::new(py);
        let e = run.states.len();
        set.set_item("run", run.run)?;
        set.set_item(
            "step",
            steps_array(py, run.states.iter().map(|st| st.step as usize)),
        )?;
        set.set_item("t", array1(py, run.states.iter().map(|st| st.t).collect()))?;
        let x: Vec<f64> = run
            .states
            .iter()
            .flat_map(|st| st.x.iter().copied())
            .collect();
        set.set_item("x", array2(py, e, n, x)?)?;
        let with_y: Vec<_> = run.states.iter().filter(|st| st.y.is_some()).collect();
        if m > 0 {
            set.set_item(
                "y_step",
                steps_array(py, with_y.iter().map(|st| st.step as usize)),
            )?;
            let y: Vec<f64> = with_y
                .iter()
                .flat_map(|st| st.y.iter().flatten().copied())
                .collect();
            set.set_item("y", array2(py, with_y.len(), m, y)?)?;
        }
        topics.set_item(format!("/runs/{}/state", run.run), set)?;
    }
    if !log.acceptance.is_empty() {
        let a = &log.acceptance;
        let set = PyDict::new(py);
        set.set_item("test", a.iter().map(|r| r.test.clone()).collect::<Vec<_>>())?;
        set.set_item(
            "state",
            PyArray1::from_vec(py, a.iter().map(|r| r.state).collect()),
        )?;
        set.set_item("step", steps_array(py, a.iter().map(|r| r.step as usize)))?;
        set.set_item(
            "t",
            array1(py, a.iter().map(|r| time(r.step as usize)).collect()),
        )?;
        for (field, values) in [
            (
                "statistic",
                a.iter().map(|r| r.statistic).collect::<Vec<_>>(),
            ),
            ("dof", a.iter().map(|r| r.dof).collect()),
            ("p_value", a.iter().map(|r| r.p_value).collect()),
            ("p_adjusted", a.iter().map(|r| r.p_adjusted).collect()),
        ] {
            set.set_item(field, array1(py, values))?;
        }
        set.set_item(
            "passed",
            PyArray1::from_vec(py, a.iter().map(|r| r.passed).collect()),
        )?;
        topics.set_item("/acceptance/results", set)?;
    }
    out.set_item("topics", topics)?;

    let attachments = PyDict::new(py);
    for a in &log.attachments {
        attachments.set_item(&a.name, PyBytes::new(py, &a.data))?;
    }
    out.set_item("attachments", attachments)?;
    let metadata = PyDict::new(py);
    for (name, record) in &log.metadata {
        let r = PyDict::new(py);
        for (k, v) in record {
            r.set_item(k, v)?;
        }
        metadata.set_item(name, r)?;
    }
    out.set_item("metadata", metadata)?;
    out.set_item("interrupted", log.status == Status::Interrupted)?;
    Ok(out)
}

/// The extension module `truthsim._truthsim`.
#[pymodule]
fn _truthsim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // Phase timings on stderr with TRUTHSIM_TIMING=1, as the CLI's (off otherwise).
    truthsim::timing::start();
    m.add_class::<PyScenario>()?;
    m.add_class::<PyAnalytic>()?;
    m.add_class::<PyRunResult>()?;
    m.add_class::<ReportTable>()?;
    m.add_function(wrap_pyfunction!(check_array, m)?)?;
    m.add_function(wrap_pyfunction!(read_log_raw, m)?)?;
    m.add("Error", py.get_type::<TruthsimError>())?;
    m.add("InputError", py.get_type::<TruthsimInputError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
