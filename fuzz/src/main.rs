//! A mutation fuzzer over truthsim's input entry points, on stable Rust (`docs/fuzzing.md`).
//!
//! Owns nothing of truthsim: it feeds mutated bytes to the public entry points a user's input
//! reaches — the scenario parser (TOML text → `Scenario` → `Prepared`: the model and its
//! discretization report), the samples CSV reader of `check --samples`, the log reader of
//! `check`/`inspect` (arbitrary bytes → `RunLog` → `Evidence` and the summary) and the unit
//! parser — and fails on the first panic, on an execution longer than the hang bound, and on a
//! process above the memory bound (the address space is limited, so an allocation beyond it
//! aborts the run). Inputs that fail are written to the crash folder.
//!
//! ```text
//! truthsim-fuzz TARGET [--execs N] [--seed S] [--crashes DIR]
//! TARGET: scenario | samples | log | units | all
//! ```
//!
//! The seed corpus is built at start from the repository: every shipped, must-fail, bench and
//! bad-fixture scenario, a samples CSV and a log made by a small run, and the units the docs use.
//! The mutator is deterministic in `--seed`: a failure is reproduced by the same command.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use truthsim::engine::Execution;
use truthsim::log::{LogWriter, RunLog, Status};
use truthsim::pipeline::{Design, Evidence, Prepared};
use truthsim::scenario::Scenario;
use truthsim::units::Unit;

/// An execution longer than this is a hang.
const HANG: Duration = Duration::from_secs(10);
/// The address-space bound of the process (allocations beyond it abort the run).
const MEMORY_BYTES: u64 = 3 << 30;
/// The resident-memory bound checked at the end.
const RSS_BOUND_MB: f64 = 1024.0;
/// Largest mutated input.
const MAX_INPUT: usize = 1 << 17;

/// SplitMix64: the mutator's generator (deterministic, no dependency).
struct Gen(u64);

impl Gen {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

/// Values that break naive number handling, spliced over numbers and anywhere.
const INTERESTING: &[&str] = &[
    "0",
    "-0",
    "-1",
    "1e308",
    "-1e308",
    "1e-308",
    "-1e-308",
    "5e-324",
    "1e15",
    "1e300",
    "nan",
    "inf",
    "-inf",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "4294967296",
    "0.1000000005",
    "1e9",
    "2e9",
    "\"\"",
    "[]",
    "[[]]",
    "{}",
    "\"../x.csv\"",
    "\"/dev/zero\"",
    "\"a\"",
    "\"m/s/sqrt(hr)\"",
    "\"1 parsec\"",
    "true",
    "\u{feff}",
    "\r",
    ";",
];

/// One mutation of `input` (`others`: the corpus, for splices).
fn mutate(g: &mut Gen, input: &[u8], others: &[Vec<u8>]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + g.below(4) {
        let len = v.len();
        match g.below(9) {
            0 if len > 0 => {
                let i = g.below(len);
                v[i] ^= 1 << g.below(8);
            }
            1 if len > 0 => {
                let i = g.below(len);
                v[i] = g.next() as u8;
            }
            2 => {
                let i = g.below(len + 1);
                const BYTES: &[u8] = b" \n=[]{},.\"0123456789e-+#";
                v.insert(i, BYTES[g.below(BYTES.len())]);
            }
            3 if len > 1 => {
                let i = g.below(len);
                let k = (1 + g.below(32)).min(len - i);
                v.drain(i..i + k);
            }
            4 if len > 1 => {
                // Duplicate a range (long lines, repeated tables).
                let i = g.below(len);
                let k = (1 + g.below(256)).min(len - i);
                let piece = v[i..i + k].to_vec();
                let at = g.below(v.len() + 1);
                v.splice(at..at, piece);
            }
            5 => {
                // A number replaced by an interesting value.
                let starts: Vec<usize> = (0..len)
                    .filter(|&i| {
                        v[i].is_ascii_digit() && (i == 0 || !v[i - 1].is_ascii_alphanumeric())
                    })
                    .collect();
                let word = INTERESTING[g.below(INTERESTING.len())].as_bytes();
                if let Some(&i) = starts.get(g.below(starts.len().max(1))) {
                    let mut j = i;
                    while j < len && (v[j].is_ascii_alphanumeric() || v[j] == b'.' || v[j] == b'-')
                    {
                        j += 1;
                    }
                    v.splice(i..j, word.iter().copied());
                } else {
                    let at = g.below(len + 1);
                    v.splice(at..at, word.iter().copied());
                }
            }
            6 if !others.is_empty() => {
                // Splice a piece of another corpus entry.
                let o = &others[g.below(others.len())];
                if !o.is_empty() {
                    let i = g.below(o.len());
                    let k = (1 + g.below(512)).min(o.len() - i);
                    let at = g.below(len + 1);
                    v.splice(at..at, o[i..i + k].iter().copied());
                }
            }
            7 => {
                // Deep nesting.
                let at = g.below(len + 1);
                let depth = 1 + g.below(2000);
                let open = if g.below(2) == 0 { b'[' } else { b'{' };
                v.splice(at..at, std::iter::repeat_n(open, depth));
            }
            _ if len > 0 => {
                // Truncate.
                v.truncate(g.below(len));
            }
            _ => {}
        }
    }
    v.truncate(MAX_INPUT);
    v
}

/// One execution of a target on an input.
type Exec = Box<dyn Fn(&[u8])>;

/// A target: its name, its seed corpus, and one execution on an input.
struct Target {
    name: &'static str,
    corpus: Vec<Vec<u8>>,
    run: Exec,
}

fn files(dir: &Path, ext: &str) -> Vec<Vec<u8>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.retain(|p| p.extension().is_some_and(|x| x == ext));
    v.sort();
    v.iter()
        .filter_map(|p| std::fs::read(p).ok())
        .filter(|b| b.len() <= MAX_INPUT)
        .collect()
}

/// A profile CSV every name a fuzzed scenario references resolves to.
const PROFILE_CSV: &[u8] = b"t_s,value\n0,0\n5,1\n10,0\n";

fn scenario_target(repo: &Path) -> Target {
    let mut corpus = Vec::new();
    for d in [
        "scenarios",
        "scenarios/must-fail",
        "tests/data/bad",
        "benches/scenarios",
        "tests/data",
    ] {
        corpus.extend(files(&repo.join(d), "toml"));
    }
    Target {
        name: "scenario",
        corpus,
        run: Box::new(|bytes| {
            let Ok(text) = std::str::from_utf8(bytes) else {
                return;
            };
            let resolve = |_: &str| -> Result<Vec<u8>, String> { Ok(PROFILE_CSV.to_vec()) };
            let Ok(s) = Scenario::from_str(text, "fuzz.toml", &resolve) else {
                return;
            };
            // The model and its discretization report, the design, the run config.
            if let Ok(p) = Prepared::new(s) {
                let d = Design::of(&p.scenario);
                let _ = p.run_config(&d.checkpoints, &d.joint);
            }
        }),
    }
}

/// Writes the samples of `runs` runs of the double integrator as CSV.
fn samples_seed(s: &Scenario) -> Vec<u8> {
    let mut s = s.clone();
    s.ensemble.runs = 40;
    s.ensemble.keep_runs = 40;
    let p = Prepared::new(s).expect("the double integrator");
    let d = Design::of(&p.scenario);
    let (r, _) = p
        .simulate(&d, Execution::Serial, &mut ())
        .expect("a small ensemble");
    let mut out = String::from("run,step,t,p,v\n");
    for k in &r.kept {
        for step in (0..=p.scenario.grid.steps()).step_by(7).chain([1, 2]) {
            let x = &k.x[step * 2..step * 2 + 2];
            out.push_str(&format!(
                "{},{step},{},{:e},{:e}\n",
                k.run,
                p.scenario.grid.time(step),
                x[0],
                x[1]
            ));
        }
    }
    out.into_bytes()
}

fn samples_target(work: &Path) -> Target {
    let s = Scenario::load("double_integrator").expect("built-in");
    let seed = samples_seed(&s);
    let design = Design::of(&s);
    let path = work.join("samples.csv");
    Target {
        name: "samples",
        corpus: vec![seed, b"run,step,p,v\n0,0,1,2\n".to_vec()],
        run: Box::new(move |bytes| {
            if std::fs::write(&path, bytes).is_ok() {
                let _ = truthsim::samples::read(&path, &s, &design.checkpoints);
            }
        }),
    }
}

/// A small finished log, as `truthsim run` writes it.
fn log_seed(work: &Path, name: &str, runs: u64) -> Vec<u8> {
    let mut s = Scenario::load(name).expect("built-in");
    s.ensemble.runs = runs;
    s.ensemble.keep_runs = 2;
    let p = Prepared::new(s).expect("prepared");
    let d = Design::of(&p.scenario);
    let out = work.join(format!("{name}.mcap"));
    let mut log = LogWriter::create(&out, &p.run_config(&d.checkpoints, &d.joint)).expect("log");
    log.attach("scenario.toml", p.scenario.source.text.as_bytes())
        .expect("attach");
    let r = p
        .run_logged(&mut log, &d, Execution::Serial, &mut ())
        .expect("a small run");
    log.finish(Status::Complete, r.ensemble.runs_completed)
        .expect("finish");
    std::fs::read(&out).expect("read the log")
}

fn log_target(work: &Path) -> Target {
    Target {
        name: "log",
        corpus: vec![
            log_seed(work, "random_walk", 300),
            log_seed(work, "gauss_markov", 300),
        ],
        run: Box::new(|bytes| {
            if let Ok(log) = RunLog::from_bytes(bytes, "fuzz.mcap") {
                let _ = Evidence::from_log(&log);
                let _ = log.summary();
            }
        }),
    }
}

fn units_target() -> Target {
    let corpus = [
        "m",
        "m/s",
        "m/s^2",
        "deg/sqrt(hr)",
        "deg/hr",
        "mg",
        "ug",
        "ug/sqrt(Hz)",
        "ppm",
        "rad/s",
        "m/s/sqrt(hr)",
        "1",
        "m^2/s^3",
        "deg/s/sqrt(Hz)",
        "km",
        "h",
        "min",
        "%",
    ];
    Target {
        name: "units",
        corpus: corpus.iter().map(|s| s.as_bytes().to_vec()).collect(),
        run: Box::new(|bytes| {
            let Ok(text) = std::str::from_utf8(bytes) else {
                return;
            };
            if let Ok(u) = Unit::parse(text, 9.80665)
                && let Ok(v) = Unit::parse("m", 9.80665)
            {
                let _ = u.convert_to(1.5, &v);
                let _ = u.per_sqrt_second();
                let _ = u.times_second();
            }
        }),
    }
}

fn limit_memory() {
    let lim = libc::rlimit {
        rlim_cur: MEMORY_BYTES,
        rlim_max: MEMORY_BYTES,
    };
    // SAFETY: setrlimit reads a valid struct; failure only leaves the limit unset.
    unsafe {
        libc::setrlimit(libc::RLIMIT_AS, &lim);
    }
}

fn peak_rss_mb() -> f64 {
    // SAFETY: getrusage writes into a zeroed struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe {
        libc::getrusage(libc::RUSAGE_SELF, &mut u);
    }
    u.ru_maxrss as f64 / 1024.0
}

/// Runs `execs` mutated inputs through `t`; returns the number of failures.
fn fuzz(t: &Target, execs: u64, seed: u64, crashes: &Path) -> u64 {
    let mut g = Gen(seed ^ t.name.len() as u64 ^ 0x5eed);
    let t0 = Instant::now();
    let mut failures = 0;
    let mut slowest = Duration::ZERO;
    let mut last_report = Instant::now();
    for i in 0..execs {
        let base = &t.corpus[g.below(t.corpus.len())];
        let input = if i < t.corpus.len() as u64 {
            t.corpus[i as usize].clone()
        } else {
            mutate(&mut g, base, &t.corpus)
        };
        let start = Instant::now();
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| (t.run)(&input)));
        let took = start.elapsed();
        slowest = slowest.max(took);
        let what = match outcome {
            Err(_) => Some("panic"),
            Ok(()) if took > HANG => Some("hang"),
            Ok(()) => None,
        };
        if let Some(what) = what {
            failures += 1;
            let _ = std::fs::create_dir_all(crashes);
            let file = crashes.join(format!("{}-{what}-{i}.bin", t.name));
            let _ = std::fs::write(&file, &input);
            eprintln!(
                "FAIL {}: {what} on execution {i} ({} ms); input saved as {}",
                t.name,
                took.as_millis(),
                file.display()
            );
        }
        if last_report.elapsed() > Duration::from_secs(30) {
            eprintln!(
                "  {}: {i} executions, {:.0} s, {failures} failures",
                t.name,
                t0.elapsed().as_secs_f64()
            );
            last_report = Instant::now();
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{:<9} {execs:>9} executions in {secs:>7.1} s ({:>8.0}/s), corpus {:>3}, slowest {:>6.1} ms, \
         {failures} failures",
        t.name,
        execs as f64 / secs.max(1e-9),
        t.corpus.len(),
        slowest.as_secs_f64() * 1e3
    );
    failures
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: truthsim-fuzz scenario|samples|log|units|all [--execs N] [--seed S] [--crashes DIR]";
    let Some(which) = args.first().cloned() else {
        eprintln!("{usage}");
        std::process::exit(2);
    };
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let number = |name: &str, default: u64| -> u64 {
        flag(name).map_or(default, |v| {
            v.parse().unwrap_or_else(|_| {
                eprintln!("error: {name}: `{v}` is not a non-negative integer\n{usage}");
                std::process::exit(2);
            })
        })
    };
    let execs = number("--execs", 10_000);
    let seed = number("--seed", 1);
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let crashes = flag("--crashes").map_or_else(|| repo.join("fuzz/crashes"), PathBuf::from);
    let work = std::env::temp_dir().join(format!("truthsim-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&work).expect("a work folder");
    // Quiet panics: each is counted and its input saved.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("panic: {info}");
    }));
    let mut targets = Vec::new();
    for name in ["scenario", "samples", "log", "units"] {
        if which == name || which == "all" {
            targets.push(match name {
                "scenario" => scenario_target(&repo),
                "samples" => samples_target(&work),
                "log" => log_target(&work),
                _ => units_target(),
            });
        }
    }
    if targets.is_empty() {
        eprintln!("{usage}");
        std::process::exit(2);
    }
    // After the seeds are made (they run small ensembles), before any mutated input.
    limit_memory();
    let mut failures = 0;
    for t in &targets {
        failures += fuzz(t, execs, seed, &crashes);
    }
    let rss = peak_rss_mb();
    println!("peak resident memory {rss:.0} MB (bound {RSS_BOUND_MB:.0} MB)");
    let _ = std::fs::remove_dir_all(&work);
    if rss > RSS_BOUND_MB {
        eprintln!("FAIL: peak resident memory {rss:.0} MB above {RSS_BOUND_MB:.0} MB");
        failures += 1;
    }
    std::process::exit(if failures == 0 { 0 } else { 1 });
}
