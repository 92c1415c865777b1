//! The `truthsim` binary: parse flags → run a command → report → exit code.
//!
//! This is the only place that picks exit codes (SPEC §3.1): 0 accepted / success, 1 acceptance
//! rejected (the run completed and its log is complete), 2 bad input, 3 runtime failure,
//! 130 interrupted. Bad input never panics: every error is printed as one paragraph naming the
//! file, the key and the problem.

mod cli;
mod commands;

use clap::Parser;

use cli::{Cli, Command};

fn main() {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // clap prints help/version to stdout (exit 0) and usage errors to stderr (exit 2).
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            std::process::exit(code);
        }
    };
    let outcome = match cli.command {
        Command::Run(args) => commands::run(args),
        Command::Check(args) => commands::check(args),
        Command::Analytic(args) => commands::analytic(args),
        Command::Inspect(args) => commands::inspect(args),
        Command::Plot(args) => commands::plot(args),
        Command::Scenarios => commands::scenarios(),
    };
    match outcome {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(e.exit_code());
        }
    }
}
