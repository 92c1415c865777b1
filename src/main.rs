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
    // A panic is a bug in truthsim, never a reaction to input: say so in one paragraph, without
    // a backtrace unless one is asked for (RUST_BACKTRACE=1).
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
            default_hook(info);
        } else {
            eprintln!(
                "truthsim: internal error (a bug, please report it with the command that caused it): {info}"
            );
        }
    }));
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
