//! What `truthsim check --samples FILE --against SCENARIO` costs, phase by phase, with and
//! without its CSV parsing: the baseline the Python package's `check_samples` (the same
//! library calls on an in-memory array) is measured against in `docs/python.md`.
//!
//! ```text
//! cargo run --release --example check_samples_cost -- SAMPLES.csv SCENARIO [REPEATS]
//! ```
//!
//! The CSV must hold every step 0 … K of every run (`run,step,<states…>`, runs 0 … R − 1, in
//! run and step order, as `python/benches/compare.py` writes it). Prints one line per repeat:
//! the CLI's path (`samples::read` of the file, then the tests) and the path without parsing
//! (the file's values already in memory: `samples::from_array`, then the same tests), in ms.

use std::time::Instant;

use truthsim::pipeline::{Design, Prepared};
use truthsim::samples;
use truthsim::scenario::Scenario;

/// The CLI's allocator (src/main.rs), as the `truthsim` binary and the Python extension use.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, csv, scenario, rest @ ..] = args.as_slice() else {
        return Err("usage: check_samples_cost SAMPLES.csv SCENARIO [REPEATS]".into());
    };
    let repeats: usize = rest.first().map_or(Ok(5), |r| r.parse())?;
    let path = std::path::Path::new(csv);

    // The file's values in memory once (this parsing is what the second path leaves out).
    let text = std::fs::read_to_string(path)?;
    let mut values = Vec::new();
    let mut runs = 0;
    for line in text.lines().skip(1).filter(|l| !l.trim().is_empty()) {
        let mut fields = line.split(',');
        let run: usize = fields.next().ok_or("no run")?.trim().parse()?;
        fields.next();
        runs = runs.max(run + 1);
        for f in fields {
            values.push(f.trim().parse::<f64>()?);
        }
    }

    for _ in 0..repeats {
        // The CLI's path: load and prepare, read the file, test.
        let t0 = Instant::now();
        let prepared = Prepared::new(Scenario::load(scenario)?)?;
        let design = Design::of(&prepared.scenario);
        let read = samples::read(path, &prepared.scenario, &design.checkpoints)?;
        let report = samples::evaluate(
            &prepared,
            &design,
            &read,
            prepared.scenario.acceptance.alpha,
        )?;
        let with_parse = t0.elapsed().as_secs_f64() * 1e3;

        // The same without parsing: the values from memory.
        let t0 = Instant::now();
        let prepared = Prepared::new(Scenario::load(scenario)?)?;
        let design = Design::of(&prepared.scenario);
        let steps: Vec<usize> = (0..=prepared.scenario.grid.steps()).collect();
        let read = samples::from_array(
            &prepared.scenario,
            &design.checkpoints,
            &values,
            runs,
            &steps,
        )?;
        let again = samples::evaluate(
            &prepared,
            &design,
            &read,
            prepared.scenario.acceptance.alpha,
        )?;
        let without_parse = t0.elapsed().as_secs_f64() * 1e3;
        assert_eq!(report, again, "the two paths must give the same report");
        println!(
            "check --samples path {with_parse:.2} ms, without CSV parsing {without_parse:.2} ms \
             ({} runs, {})",
            read.evidence.runs,
            report.verdict.as_str()
        );
    }
    Ok(())
}
