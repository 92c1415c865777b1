//! What the design filters cost (issue #12): `ex4_18_filters` with its two `[[filter]]` tables
//! against the same scenario with them removed, whole process (`truthsim run … --quiet`), the
//! two alternated in every repetition so machine load hits them alike; and the filters' shared
//! work — the gains K_k and P̂_k (a gains-only walk, what the simulator needs) and the full
//! covariance analysis the first wave carries — against the run with filters. Medians and
//! their ratios, measured in this one run.
//!
//! Run: `cargo bench --bench filters` (add `-- --reps 9` for more repetitions).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use truthsim::discrete::{Discretizer, QdMethod, Segment};
use truthsim::filter::{FilterWalk, WalkSink};
use truthsim::scenario::{Scenario, builtin_text};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn process(arg: &Path, out: &PathBuf) -> f64 {
    let t = Instant::now();
    let st = Command::new(env!("CARGO_BIN_EXE_truthsim"))
        .arg("run")
        .arg(arg)
        .args(["--quiet", "--out"])
        .arg(out)
        .status()
        .expect("spawn truthsim");
    let dt = t.elapsed().as_secs_f64();
    assert!(
        st.code().is_some_and(|c| c == 0 || c == 1),
        "truthsim run {}: {st}",
        arg.display()
    );
    dt
}

struct Nothing;
impl WalkSink for Nothing {}

/// Every filter of `s` walked over the whole run, gains only or with the analysis, on the
/// truth's exact steps `truth` (in a run they are the run's own segments: the walk does not
/// discretize the truth again).
fn walks(s: &Scenario, truth: &Segment, analytic: bool) -> f64 {
    let t = Instant::now();
    for d in &s.filters {
        let mut w = FilterWalk::new(&s.model, &s.grid, s.measurement_every, d, analytic, &[])
            .expect("walk");
        w.advance_on(s.grid.steps(), Some(truth), &mut Nothing)
            .expect("advance");
        std::hint::black_box(w.summary());
    }
    t.elapsed().as_secs_f64()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let reps = args
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(5usize);
    let dir = std::env::temp_dir().join(format!("truthsim-bench-filters-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let text = builtin_text("ex4_18_filters").expect("built-in");
    let with = dir.join("with.toml");
    let without = dir.join("without.toml");
    std::fs::write(&with, text).expect("write");
    let cut = text.find("[[filter]]").expect("a filter table");
    std::fs::write(&without, &text[..cut]).expect("write");
    let s = Scenario::load(with.to_str().expect("utf-8")).expect("scenario");
    let truth = Discretizer::new(&s.model, &s.grid, QdMethod::Exact)
        .and_then(|d| d.segment(0, s.grid.steps()))
        .expect("discretize")
        .0;
    let out = dir.join("x.mcap");
    let (mut tw, mut to, mut tg, mut ta) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..reps {
        to.push(process(&without, &out));
        tw.push(process(&with, &out));
        tg.push(walks(&s, &truth, false));
        ta.push(walks(&s, &truth, true));
    }
    let (w, o, g, a) = (median(tw), median(to), median(tg), median(ta));
    println!(
        "ex4_18_filters, {} runs × {} steps, {reps} repetitions (medians)",
        s.ensemble.runs,
        s.grid.steps()
    );
    println!("  process without [[filter]]   {o:8.3} s");
    println!(
        "  process with both filters    {w:8.3} s   ratio {:.2} (bound 1.8)",
        w / o
    );
    println!(
        "  gains K_k, P̂_k (shared)      {g:8.3} s   {:.1} % of the run with filters (bound 10 %)",
        100.0 * g / w
    );
    println!(
        "  gains + covariance analysis  {a:8.3} s   {:.1} % of the run with filters",
        100.0 * a / w
    );
    let _ = std::fs::remove_dir_all(&dir);
}
