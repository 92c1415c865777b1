//! Command-line flags (`docs/cli.md`) and the terminal progress bar.
//!
//! Owns the low-level argument structs (they mirror the flags; validation into domain values
//! happens in the commands) and the only code that knows about terminals: the indicatif progress
//! bar, shown on a TTY and silent otherwise or with `--quiet`. Exit codes are chosen in `main.rs`.

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressState, ProgressStyle};

/// Monte Carlo engine for linear stochastic (Gauss–Markov) truth models.
#[derive(Debug, Parser)]
#[command(name = "truthsim", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate an ensemble, compare it with the analytic covariance, log everything to MCAP.
    Run(RunArgs),
    /// Merge the shard logs of one ensemble into its log, identical to a single-machine run.
    Merge(MergeArgs),
    /// Re-run the acceptance tests on a finished log, or on another simulator's samples.
    Check(CheckArgs),
    /// Print the discretization and the analytic mean and covariance of a scenario.
    Analytic(AnalyticArgs),
    /// Summarize an MCAP log: run config, topics, message counts, status, verdicts.
    Inspect(InspectArgs),
    /// Render an SVG report of a log: sample vs analytic σ(t) with acceptance bands.
    Plot(PlotArgs),
    /// List the built-in scenarios.
    Scenarios,
    /// Write a built-in INS trajectory (stationary, straight, turn, flight) as a CSV file.
    Trajectory(TrajectoryArgs),
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// A scenario TOML file or the name of a built-in scenario (default: Example 4.18).
    pub scenario: Option<String>,
    /// Number of Monte Carlo runs (overrides `[ensemble] runs`; at least 2).
    #[arg(long, allow_negative_numbers = true)]
    pub runs: Option<u64>,
    /// Master seed (overrides `[ensemble] seed`).
    #[arg(long, allow_negative_numbers = true)]
    pub seed: Option<u64>,
    /// Worker threads (default: all cores).
    #[arg(long, allow_negative_numbers = true)]
    pub threads: Option<usize>,
    /// Simulated duration in seconds (overrides `[time] duration_s`; a whole number of steps).
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Output MCAP log (default: `<scenario>.mcap` in the current folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep the trajectories of runs 0 … M−1 in the log.
    #[arg(long = "keep-runs", allow_negative_numbers = true)]
    pub keep_runs: Option<usize>,
    /// Family-wise significance level of the acceptance tests.
    #[arg(long, allow_negative_numbers = true)]
    pub alpha: Option<f64>,
    /// No progress bar and no summary table (errors still go to stderr).
    #[arg(long)]
    pub quiet: bool,
    /// Replay run I alone and print its trajectory as CSV (no ensemble, no log).
    #[arg(long = "replay-run", allow_negative_numbers = true)]
    pub replay_run: Option<u64>,
    /// Run shard I of K (0-based) of the ensemble and write a shard log for `truthsim merge`;
    /// `auto` takes I and K from a Slurm array task or a Kubernetes indexed job
    /// (docs/distributed.md).
    #[arg(long, value_name = "I/K|auto")]
    pub shard: Option<String>,
    /// K for `--shard auto` where the environment does not give it (a Kubernetes indexed job,
    /// a resubmitted Slurm index).
    #[arg(long, value_name = "K", allow_negative_numbers = true)]
    pub shards: Option<usize>,
    /// Exit 1 unless every design filter's consistency verdict is `consistent` (by default
    /// the verdict about the user's filter does not change the exit code; docs/filters.md §5).
    #[arg(long = "require-consistent-filter")]
    pub require_consistent_filter: bool,
}

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The shard logs of one ensemble (`truthsim run --shard`), in any order.
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
    /// The merged log.
    #[arg(long)]
    pub out: PathBuf,
    /// Merge the shards that are there into a log marked `partial` (missing or interrupted
    /// shards left out) instead of refusing.
    #[arg(long = "allow-partial")]
    pub allow_partial: bool,
    /// No progress bar and no summary table.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The MCAP log to check (omit with --samples).
    pub log: Option<PathBuf>,
    /// Check against this scenario instead of the one attached to the log.
    #[arg(long)]
    pub against: Option<String>,
    /// Another simulator's runs: CSV `run,step,<state names…>` or an MCAP with /runs/<i>/state.
    #[arg(long)]
    pub samples: Option<PathBuf>,
    /// Family-wise significance level.
    #[arg(long, allow_negative_numbers = true)]
    pub alpha: Option<f64>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Check a log even though it lacks CRCs (truthsim writes them; a log without them was
    /// changed after it was written and its numbers cannot be verified).
    #[arg(long = "allow-missing-crc")]
    pub allow_missing_crc: bool,
}

#[derive(Debug, Args)]
pub struct AnalyticArgs {
    /// A scenario TOML file or the name of a built-in scenario.
    pub scenario: String,
    /// Print the analytic moments as one JSON object (docs/cli.md) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Qd method: exact (default), taylor (4.119) or first-order (4.111).
    #[arg(long, default_value = "exact")]
    pub qd: String,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    pub log: PathBuf,
}

#[derive(Debug, Args)]
pub struct PlotArgs {
    pub log: PathBuf,
    /// Output SVG (default: the log's name with `.svg`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `truthsim trajectory KIND …`: the keys of an `ins_ned` block's `trajectory` table as flags,
/// each a number in SI units or a quantity with its unit (`"45 deg"`, `"2 km"`).
#[derive(Debug, Args)]
pub struct TrajectoryArgs {
    /// `stationary`, `straight`, `turn` or `flight`.
    pub kind: String,
    /// Latitude (an angle with its unit, e.g. "45 deg").
    #[arg(long, allow_hyphen_values = true)]
    pub lat: Option<String>,
    /// Longitude (default 0 deg).
    #[arg(long, allow_hyphen_values = true)]
    pub lon: Option<String>,
    /// Height above the WGS-84 ellipsoid (default 0 m).
    #[arg(long, allow_hyphen_values = true)]
    pub h: Option<String>,
    /// Roll of a stationary trajectory.
    #[arg(long, allow_hyphen_values = true)]
    pub roll: Option<String>,
    /// Pitch of a stationary trajectory.
    #[arg(long, allow_hyphen_values = true)]
    pub pitch: Option<String>,
    /// Yaw of a stationary trajectory.
    #[arg(long, allow_hyphen_values = true)]
    pub yaw: Option<String>,
    /// Ground speed (straight, turn, flight).
    #[arg(long, allow_hyphen_values = true)]
    pub speed: Option<String>,
    /// Heading at the start (straight, turn, flight).
    #[arg(long, allow_hyphen_values = true)]
    pub heading: Option<String>,
    /// Turn radius (positive: to the right).
    #[arg(long, allow_hyphen_values = true)]
    pub radius: Option<String>,
    /// Turn rate (positive: to the right), e.g. "3 deg/s".
    #[arg(long, allow_hyphen_values = true)]
    pub rate: Option<String>,
    /// Length (not for flight, whose legs give it).
    #[arg(long, allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// Row spacing (default 1 s; a stationary trajectory: its duration).
    #[arg(long, allow_hyphen_values = true)]
    pub dt: Option<String>,
    /// A leg of a flight, in order: "straight,DURATION" or "turn,DURATION,rate=R|radius=R",
    /// e.g. --leg "straight,240 s" --leg "turn,120 s,rate=3 deg/s".
    #[arg(long = "leg", allow_hyphen_values = true)]
    pub legs: Vec<String>,
    /// Write angles in degrees (`*_deg` columns) instead of radians (which read back exactly).
    #[arg(long)]
    pub degrees: bool,
    /// The CSV file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// A progress bar over runs, drawn on stderr only when it is a terminal and not `quiet`.
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    pub fn new(total_runs: u64, quiet: bool) -> Self {
        let visible = !quiet && std::io::stderr().is_terminal();
        let bar = if visible {
            ProgressBar::with_draw_target(Some(total_runs), ProgressDrawTarget::stderr())
        } else {
            ProgressBar::hidden()
        };
        // `wide_bar` takes what the line leaves, so the bar never wraps on a narrow terminal
        // (a wrapped bar redraws as a stack of lines); the rate is whole runs per second.
        if let Ok(style) = ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} runs ({rate}, ETA {eta})",
        ) {
            let rate = |state: &ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:.0} runs/s", state.per_sec());
            };
            bar.set_style(style.with_key("rate", rate));
        }
        Progress { bar }
    }

    pub fn set(&self, runs_done: u64) {
        self.bar.set_position(runs_done);
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
