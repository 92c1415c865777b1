//! The `truthsim` binary: parse flags → run a command → report → exit code.
//!
//! This is the only place that picks exit codes (`docs/cli.md`, "Exit codes"): 0 accepted /
//! success, 1 acceptance rejected (the run completed and its log is complete), 2 bad input,
//! 3 runtime failure, 130 interrupted. Bad input never panics: every error is printed as one
//! paragraph naming the file, the key and the problem.

mod cli;
mod commands;

use clap::Parser;

use cli::{Cli, Command};

/// The allocator (measured in `docs/performance.md`): mimalloc's thread-local free lists make
/// the many small allocations of the discretization, the analytic side and the log cheaper than
/// glibc's per-thread arenas (whole `truthsim run`: −5 % on W2, −6 % on W1, −13 % on the default
/// scenario against glibc with a 16 MiB `M_TOP_PAD`). Built with `no_thp`: with transparent huge
/// pages a W2 run was another 8 % faster, but the peak RSS of the same W1 run varied between 52
/// and 64 MB (memory is committed in 2 MiB pages, wherever a thread first touches it), against a
/// steady 26 MB with 4 KiB pages — and the peak memory must not depend on the number of runs.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    truthsim::timing::start();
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
            // Help and version go to stdout as clap renders them (exit 0); a usage error is bad
            // input: one paragraph on stderr (exit 2), like every other input error.
            if !e.use_stderr() {
                let _ = e.print();
                std::process::exit(0);
            }
            eprintln!("{}", one_paragraph(&e.render().to_string()));
            std::process::exit(2);
        }
    };
    // Before any work: a Ctrl-C from here on stops the command cleanly (commands::install_ctrlc).
    commands::install_ctrlc();
    let outcome = match cli.command {
        Command::Run(args) => commands::run(args),
        Command::Merge(args) => commands::merge(args),
        Command::Check(args) => commands::check(args),
        Command::Analytic(args) => commands::analytic(args),
        Command::Inspect(args) => commands::inspect(args),
        Command::Plot(args) => commands::plot(args),
        Command::Scenarios => commands::scenarios(),
        Command::Trajectory(args) => commands::trajectory(args),
    };
    match outcome {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(e.exit_code());
        }
    }
}

/// clap's multi-paragraph usage error (message, tip, usage, pointer to --help) as one paragraph:
/// the lines of each paragraph joined by spaces, the paragraphs by "; ".
fn one_paragraph(text: &str) -> String {
    text.split("\n\n")
        .map(|para| {
            para.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .collect::<Vec<_>>()
                .join(" ")
        })
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}
