//! Reading another simulator's ensemble for `truthsim check --samples FILE --against SCENARIO`.
//!
//! Owns the two accepted layouts: a CSV with a header `run,step,<state names…>` (an optional
//! `t` column and the scenario's measurement columns are allowed and ignored; states are matched
//! by name, in any order), and an MCAP file with `/runs/<i>/state` topics (truthsim's own kept
//! runs, or any tool writing that schema). Only the acceptance checkpoints are kept in memory.
//! Errors name the file, the line or topic, and the column. Text input also reports how many
//! significant digits its values carry ([`Samples::digits`]): the structural checks and the
//! one-step innovation tests depend on it.
//!
//! The same evidence also comes from memory ([`from_array`], an array of runs × steps × states:
//! the Python package's `check_samples`), and [`evaluate`] runs `check`'s tests on it with
//! `check`'s configuration.

use std::io::BufRead;
use std::path::Path;

use crate::acceptance::{AcceptanceConfig, AcceptanceReport, try_evaluate_with};
use crate::error::{Error, InputError};
use crate::pipeline::{Design, Evidence, Prepared};
use crate::scenario::Scenario;

/// Bound on the raw sample kept for the normality test (the engine's cap).
const SAMPLE_CAP: usize = crate::engine::DEFAULT_SAMPLE_CAP;

/// Another simulator's ensemble, reduced to what the acceptance tests read.
#[derive(Debug, Clone)]
pub struct Samples {
    /// The sample moments at the checkpoints, their stack over all checkpoints, and the raw
    /// states of the first runs (at most the engine's sample cap), in the scenario's state order
    /// and units; no measurement moments (measurement columns are not read).
    pub evidence: Evidence,
    /// The most significant digits any state value was written with, for text (CSV) input;
    /// `None` for binary doubles (MCAP), which are exact. A CSV printed with `%.9g` says 9; one
    /// in shortest round-trip form (as `truthsim run --replay-run` writes) says 16–17.
    pub digits: Option<usize>,
}

/// Relative precision of values written with `digits` significant digits (`None`: binary
/// doubles): half a unit of the last written digit, relative to the leading one, and at least
/// the double-precision unit roundoff.
pub fn relative_precision(digits: Option<usize>) -> f64 {
    match digits {
        Some(d) => (0.5 * 10f64.powi(1 - d as i32)).max(f64::EPSILON / 2.0),
        None => f64::EPSILON / 2.0,
    }
}

/// Significant digits of a decimal number as written: from the first nonzero digit to the last
/// digit of the mantissa (`"1.2300e-4"` → 5, `"0.05"` → 1, `"100"` → 3).
fn significant_digits(text: &str) -> usize {
    let mantissa = text.split(['e', 'E']).next().unwrap_or("");
    mantissa
        .chars()
        .filter(char::is_ascii_digit)
        .skip_while(|&c| c == '0')
        .count()
}

/// Reads `path` (CSV, or MCAP by its magic bytes) into acceptance evidence at `checkpoints`
/// (steps of `scenario`'s grid): states are matched to `scenario`'s by name, every run must
/// have every checkpoint, and only those epochs are kept.
///
/// # Errors
/// An [`InputError`] naming the file and the line and column (CSV) or topic (MCAP): a missing or
/// unknown column, a value that is not a finite number, a step beyond the grid, other state
/// names, fewer than 2 runs, a run that misses a checkpoint.
pub fn read(
    path: &Path,
    scenario: &Scenario,
    checkpoints: &[usize],
) -> Result<Samples, InputError> {
    let shown = path.display().to_string();
    crate::files::check_regular(
        path,
        crate::files::MAX_TEXT_BYTES.max(crate::files::MAX_LOG_BYTES),
    )
    .map_err(|e| InputError::at("", format!("the samples file {e}")).in_file(&shown))?;
    let mut head = [0u8; 8];
    let is_mcap = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .map(|_| &head[1..5] == b"MCAP")
        .unwrap_or(false);
    let n = scenario.model.n();
    let result = if is_mcap {
        let log = crate::log::RunLog::open(path)?;
        let names = scenario.model.state_names();
        if log.config.states != names {
            return Err(InputError::at(
                "truthsim.run_config.states",
                format!(
                    "the samples' states {:?} differ from the scenario's {:?}",
                    log.config.states, names
                ),
            )
            .in_file(&shown));
        }
        if log.runs.is_empty() {
            return Err(
                InputError::at("/runs/<i>/state", "the file has no kept runs").in_file(&shown),
            );
        }
        Evidence::from_trajectories(n, checkpoints, SAMPLE_CAP, &mut |visit| {
            for run in &log.runs {
                for st in &run.states {
                    visit(run.run, st.step as usize, &st.x);
                }
            }
            Ok(())
        })
        .map(|evidence| Samples {
            evidence,
            digits: None,
        })
    } else {
        let mut digits = 0;
        Evidence::from_trajectories(n, checkpoints, SAMPLE_CAP, &mut |visit| {
            read_csv(path, scenario, checkpoints, &mut digits, visit)
        })
        .map(|evidence| Samples {
            evidence,
            digits: Some(digits),
        })
    };
    result.map_err(|e| e.in_file(&shown))
}

fn read_csv(
    path: &Path,
    scenario: &Scenario,
    checkpoints: &[usize],
    digits: &mut usize,
    visit: &mut dyn FnMut(u64, usize, &[f64]),
) -> Result<(), InputError> {
    let file = std::fs::File::open(path)
        .map_err(|e| InputError::at("", format!("cannot read the samples file: {e}")))?;
    let mut lines = std::io::BufReader::new(file).lines();
    let header = match lines.next() {
        Some(Ok(h)) => h,
        Some(Err(e)) => return Err(InputError::at("line 1", format!("cannot read: {e}"))),
        None => {
            return Err(InputError::at(
                "line 1",
                "the file is empty; expected a header run,step,<states…>",
            ));
        }
    };
    // A spreadsheet's "CSV UTF-8" export starts with a byte-order mark.
    let header = header
        .strip_prefix('\u{feff}')
        .unwrap_or(&header)
        .to_string();
    if header.trim_end_matches('\r').contains('\r') {
        return Err(InputError::at(
            "line 1",
            "the file uses CR-only line endings (classic Mac OS): save it with LF or CRLF line \
             endings",
        ));
    }
    if !header.contains(',') && header.contains(';') {
        return Err(InputError::at(
            "line 1",
            "the fields are separated by `;` (a spreadsheet's export for a locale with decimal \
             commas): truthsim reads comma-separated values with `.` as the decimal point",
        ));
    }
    let cols: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let find = |name: &str| cols.iter().position(|c| c == name);
    let run_col =
        find("run").ok_or_else(|| InputError::at("line 1", "the header has no `run` column"))?;
    let step_col =
        find("step").ok_or_else(|| InputError::at("line 1", "the header has no `step` column"))?;
    let names = scenario.model.state_names();
    let mut state_cols = Vec::with_capacity(names.len());
    for name in &names {
        state_cols.push(find(name).ok_or_else(|| {
            InputError::at(
                "line 1",
                format!("the header has no column for state `{name}` (header: {header})"),
            )
        })?);
    }
    let meas = scenario.model.measurement_names();
    for c in &cols {
        let known = c == "run" || c == "step" || c == "t" || names.contains(c) || meas.contains(c);
        if !known {
            return Err(InputError::at(
                "line 1",
                format!(
                    "unknown column `{c}`: expected run, step, an optional t, the states {names:?} and the measurements {meas:?}"
                ),
            ));
        }
    }
    let t_col = find("t");
    let steps = scenario.grid.steps();
    let mut x = vec![0.0; names.len()];
    let mut seen = Seen::new(used_steps(checkpoints), steps);
    for (i, line) in lines.enumerate() {
        let lineno = i + 2;
        let line = line
            .map_err(|e| InputError::at(format!("line {lineno}"), format!("cannot read: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != cols.len() {
            let hint = if line.contains(';') {
                " (it contains `;`: values are separated by `,`, with `.` as the decimal point)"
            } else {
                ""
            };
            return Err(InputError::at(
                format!("line {lineno}"),
                format!(
                    "has {} fields, the header has {}{hint}",
                    fields.len(),
                    cols.len()
                ),
            ));
        }
        let run: u64 = fields[run_col].parse().map_err(|_| {
            InputError::at(
                format!("line {lineno}.run"),
                format!("not a run index: {:?}", fields[run_col]),
            )
        })?;
        let step: usize = fields[step_col].parse().map_err(|_| {
            InputError::at(
                format!("line {lineno}.step"),
                format!("not a step index: {:?}", fields[step_col]),
            )
        })?;
        if step > steps {
            return Err(InputError::at(
                format!("line {lineno}.step"),
                format!("step {step} is beyond the scenario's last step {steps}"),
            ));
        }
        if let Some(tc) = t_col {
            let t: f64 = fields[tc].parse().map_err(|_| {
                InputError::at(
                    format!("line {lineno}.t"),
                    format!("not a number: {:?}", fields[tc]),
                )
            })?;
            let want = scenario.grid.time(step);
            if !t.is_finite() || (t - want).abs() > 0.5 * scenario.grid.dt_s() {
                return Err(InputError::at(
                    format!("line {lineno}.t"),
                    format!(
                        "t = {} is not the time of step {step} (step · dt = {})",
                        fields[tc],
                        crate::log::metadata::f64_text(want)
                    ),
                ));
            }
        }
        if let Some(first) = seen.insert(run, step, lineno) {
            let first = match first {
                Some(l) => l,
                None => first_line_of(path, run_col, step_col, run, step).unwrap_or(0),
            };
            return Err(InputError::at(
                format!("line {lineno}"),
                format!("repeats run {run}, step {step} of line {first}: each (run, step) once"),
            ));
        }
        for (j, &c) in state_cols.iter().enumerate() {
            let v: f64 = fields[c].parse().map_err(|_| {
                InputError::at(
                    format!("line {lineno}.{}", names[j]),
                    format!("not a number: {:?}", fields[c]),
                )
            })?;
            if !v.is_finite() {
                return Err(InputError::at(
                    format!("line {lineno}.{}", names[j]),
                    format!("must be finite, got {v}"),
                ));
            }
            *digits = (*digits).max(significant_digits(fields[c]));
            x[j] = v;
        }
        visit(run, step, &x);
    }
    Ok(())
}

/// The steps where a sample's value is used (the checkpoints and the step after each): a
/// repeat there is found exactly, with both lines.
fn used_steps(checkpoints: &[usize]) -> Vec<usize> {
    let mut v: Vec<usize> = checkpoints.iter().flat_map(|&k| [k, k + 1]).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Memory the (run, step) repeat check may take for the steps outside [`used_steps`].
const SEEN_BITS_BYTES: usize = 64 << 20;

/// The (run, step) pairs read so far: with their line at the used steps, as bits elsewhere
/// (within [`SEEN_BITS_BYTES`]; beyond it, repeats at unused steps — which change nothing — are
/// not looked for).
struct Seen {
    used: Vec<usize>,
    lines: std::collections::HashMap<(u64, usize), usize>,
    bits: std::collections::HashMap<u64, Vec<u64>>,
    words: usize,
    bytes: usize,
}

impl Seen {
    fn new(used: Vec<usize>, steps: usize) -> Self {
        Seen {
            used,
            lines: Default::default(),
            bits: Default::default(),
            words: (steps + 1).div_ceil(64),
            bytes: 0,
        }
    }

    /// Records (run, step) at `line`; `Some(first)` when it was there already (`first` = its
    /// line when known).
    fn insert(&mut self, run: u64, step: usize, line: usize) -> Option<Option<usize>> {
        if self.used.binary_search(&step).is_ok() {
            return match self.lines.insert((run, step), line) {
                Some(first) => {
                    self.lines.insert((run, step), first);
                    Some(Some(first))
                }
                None => None,
            };
        }
        let words = self.words;
        let bits = match self.bits.get_mut(&run) {
            Some(b) => b,
            None => {
                if self.bytes + 8 * words > SEEN_BITS_BYTES {
                    return None;
                }
                self.bytes += 8 * words;
                self.bits.entry(run).or_insert_with(|| vec![0; words])
            }
        };
        let (w, b) = (step / 64, 1u64 << (step % 64));
        if bits[w] & b != 0 {
            return Some(None);
        }
        bits[w] |= b;
        None
    }
}

/// The first line of the CSV at `path` holding (run, step) (a second pass, only to name it in
/// an error).
fn first_line_of(
    path: &Path,
    run_col: usize,
    step_col: usize,
    run: u64,
    step: usize,
) -> Option<usize> {
    let file = std::fs::File::open(path).ok()?;
    for (i, line) in std::io::BufReader::new(file).lines().enumerate().skip(1) {
        let line = line.ok()?;
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.get(run_col).and_then(|r| r.parse::<u64>().ok()) == Some(run)
            && f.get(step_col).and_then(|k| k.parse::<usize>().ok()) == Some(step)
        {
            return Some(i + 1);
        }
    }
    None
}

/// Significant digits text samples need for the one-step innovation tests (the innovations
/// x_{k+1} − Φ_k x_k are differences of nearly equal numbers).
pub const MIN_INNOVATION_DIGITS: usize = 15;

/// Samples held in memory: `x` is `runs` runs × `steps.len()` epochs × n states in C order
/// (`x[(r * steps.len() + j) * n + i]` is state i of run r at step `steps[j]`), the states in
/// the scenario's order and units, as doubles (exact: [`Samples::digits`] is `None`). The same
/// evidence `check --samples` builds from a file holding those rows, for `checkpoints` (steps of
/// `scenario`'s grid) — every one of them must be among `steps`.
///
/// # Errors
/// An [`InputError`] at `x` (its length, a value that is not finite, named `x[r, j, i]`) or at
/// `steps` (a step beyond the grid, a repeated step, a missing checkpoint), or fewer than 2 runs.
pub fn from_array(
    scenario: &Scenario,
    checkpoints: &[usize],
    x: &[f64],
    runs: usize,
    steps: &[usize],
) -> Result<Samples, InputError> {
    let n = scenario.model.n();
    let e = steps.len();
    if runs.checked_mul(e).and_then(|v| v.checked_mul(n)) != Some(x.len()) {
        return Err(InputError::at(
            "x",
            format!(
                "has {} values, expected runs × steps × states = {runs} × {e} × {n}",
                x.len()
            ),
        ));
    }
    let last = scenario.grid.steps();
    let mut seen = std::collections::BTreeSet::new();
    for (j, &k) in steps.iter().enumerate() {
        if k > last {
            return Err(InputError::at(
                format!("steps[{j}]"),
                format!("step {k} is beyond the scenario's last step {last}"),
            ));
        }
        if !seen.insert(k) {
            return Err(InputError::at(
                format!("steps[{j}]"),
                format!("step {k} appears twice"),
            ));
        }
    }
    if let Some(k) = checkpoints.iter().find(|k| !seen.contains(k)) {
        return Err(InputError::at(
            "steps",
            format!(
                "has no step {k}, a checkpoint of the scenario's acceptance design \
                 (checkpoints {checkpoints:?})"
            ),
        ));
    }
    if let Some(at) = x.iter().position(|v| !v.is_finite()) {
        let (r, j, i) = (at / (e * n), (at / n) % e, at % n);
        return Err(InputError::at(
            format!("x[{r}, {j}, {i}]"),
            format!("must be finite, got {}", x[at]),
        ));
    }
    let evidence = Evidence::from_trajectories(n, checkpoints, SAMPLE_CAP, &mut |visit| {
        for (r, run) in x.chunks_exact((e * n).max(1)).enumerate() {
            for (j, &k) in steps.iter().enumerate() {
                visit(r as u64, k, &run[j * n..(j + 1) * n]);
            }
        }
        Ok(())
    })?;
    Ok(Samples {
        evidence,
        digits: None,
    })
}

/// The acceptance tests of `truthsim check` on `samples` against `prepared` under `design` at
/// family-wise `alpha`, with `check`'s configuration: the exact-zero checks allow the rounding of
/// values written with [`Samples::digits`] digits, and the one-step innovation tests are left
/// out below [`MIN_INNOVATION_DIGITS`] digits.
///
/// # Errors
/// Evidence that does not fit the model, a numerical failure of the analytic side or the tests.
pub fn evaluate(
    prepared: &Prepared,
    design: &Design,
    samples: &Samples,
    alpha: f64,
) -> Result<AcceptanceReport, Error> {
    let mut input = prepared.acceptance_input(&samples.evidence, design)?;
    let mut config = AcceptanceConfig::default();
    config.zero_rel_tol = config
        .zero_rel_tol
        .max(10.0 * relative_precision(samples.digits));
    if samples.digits.is_some_and(|d| d < MIN_INNOVATION_DIGITS) {
        input.innovations.clear();
    }
    Ok(try_evaluate_with(&input, alpha, &config)?)
}

#[cfg(test)]
mod tests {
    use super::significant_digits;

    #[test]
    fn significant_digits_count_the_written_mantissa() {
        for (text, d) in [
            ("1.2300e-4", 5),
            ("0.05", 1),
            ("100", 3),
            ("-3.141592653589793", 16),
            ("0e0", 0),
            ("1.3710622108070988e-1", 17),
            ("+7.5E+3", 2),
        ] {
            assert_eq!(significant_digits(text), d, "{text}");
        }
    }
}
