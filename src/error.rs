//! Typed errors of the library.
//!
//! Owns the error vocabulary shared by every stage: an [`InputError`] names *where* bad input is
//! (file, key path) and *why*; a [`NumericalError`] says which computation failed. The binary maps
//! [`Error::exit_code`] to the process exit code; nothing else in the library picks exit codes.

use std::fmt;

/// Bad user input: a scenario file, a flag or a log that cannot be used.
///
/// `key` is a dotted key path such as `model.states[2].tau_s` (empty when the problem is the
/// whole file); `file` is the file the key lives in (empty for flags).
#[derive(Debug, Clone, PartialEq)]
pub struct InputError {
    /// The file the bad value lives in, as the user named it (empty for a flag, or until the
    /// loader fills it in with [`InputError::in_file`]).
    pub file: String,
    /// Dotted key path with 0-based `[i]` indices (`model.blocks[2].tau_s`), or the flag
    /// (`--runs`); empty when the problem is the whole file.
    pub key: String,
    /// What is wrong, in words, with the offending value where it helps (`must be > 0, got -1`).
    pub reason: String,
}

impl InputError {
    /// An error at `key` with `reason`, file not yet known (the scenario loader fills it in).
    pub fn at(key: impl Into<String>, reason: impl Into<String>) -> Self {
        InputError {
            file: String::new(),
            key: key.into(),
            reason: compact_numbers(&reason.into()),
        }
    }

    /// Attach the file name (keeps an already set one).
    pub fn in_file(mut self, file: impl Into<String>) -> Self {
        if self.file.is_empty() {
            self.file = file.into();
        }
        self
    }

    /// Prefix the key path with `prefix` (`prefix.key`, or `prefix` alone when `key` is empty).
    pub fn under(mut self, prefix: &str) -> Self {
        if prefix.is_empty() {
            return self;
        }
        self.key = if self.key.is_empty() {
            prefix.to_string()
        } else if self.key.starts_with('[') {
            format!("{prefix}{}", self.key)
        } else {
            format!("{prefix}.{}", self.key)
        };
        self
    }
}

/// Longest plain decimal a message keeps as written; longer ones (Rust prints an f64 such as
/// 1e-308 with all its 300 zeros) are rewritten in shortest round-trip form with an exponent.
const MAX_PLAIN_DIGITS: usize = 21;

/// `text` with every over-long decimal number (an f64 printed by `{}`) in shortest round-trip
/// exponent form: `-0.000…01` (300 digits) becomes `-1e-308`. The number is the same double.
pub fn compact_numbers(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let mut copied = 0;
    while i < b.len() {
        let starts = b[i].is_ascii_digit()
            && (i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'.'));
        if !starts {
            i += 1;
            continue;
        }
        let mut j = i;
        while j < b.len() && (b[j].is_ascii_digit() || b[j] == b'.') {
            j += 1;
        }
        let token = &text[i..j];
        let digits = token.bytes().filter(u8::is_ascii_digit).count();
        if digits > MAX_PLAIN_DIGITS
            && token.bytes().filter(|&c| c == b'.').count() <= 1
            && let Ok(v) = token.parse::<f64>()
            && v.is_finite()
        {
            out.push_str(&text[copied..i]);
            out.push_str(&serde_json::to_string(&v).unwrap_or_else(|_| token.to_string()));
            copied = j;
        }
        i = j;
    }
    out.push_str(&text[copied..]);
    out
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.file.is_empty(), self.key.is_empty()) {
            (false, false) => write!(f, "{}: {}: {}", self.file, self.key, self.reason),
            (false, true) => write!(f, "{}: {}", self.file, self.reason),
            (true, false) => write!(f, "{}: {}", self.key, self.reason),
            (true, true) => write!(f, "{}", self.reason),
        }
    }
}

impl std::error::Error for InputError {}

/// A numerical computation that could not be carried out (a non-finite result, a matrix that is
/// significantly indefinite where a covariance was expected, a failed factorization).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("numerical failure in {context}: {reason}")]
pub struct NumericalError {
    /// The computation that failed (e.g. `discretization step 12`).
    pub context: String,
    /// Why it failed (e.g. `a value is NaN or infinite`).
    pub reason: String,
}

impl NumericalError {
    /// A failure of the computation `context` for `reason`.
    pub fn new(context: impl Into<String>, reason: impl Into<String>) -> Self {
        NumericalError {
            context: context.into(),
            reason: reason.into(),
        }
    }
}

/// Every error the library returns.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Bad input (scenario, flag, log): exit code 2.
    #[error("{0}")]
    Input(#[from] InputError),
    /// A numerical failure on valid input (e.g. a model that diverges): exit code 3.
    #[error("{0}")]
    Numerical(#[from] NumericalError),
    /// An operating-system I/O failure: exit code 3.
    #[error("{context}: {source}")]
    Io {
        /// What was being done, naming the file (e.g. `writing run.mcap`).
        context: String,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The run was stopped by its stop flag (Ctrl-C) before all runs finished; what finished
    /// is kept by the caller (the CLI writes a log marked `interrupted`): exit code 130.
    #[error("interrupted")]
    Interrupted,
}

impl Error {
    /// An [`Error::Io`] for `source` while doing `context`.
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }

    /// The process exit code of `docs/cli.md` ("Exit codes"): 2 bad input, 3 runtime failure,
    /// 130 interrupted.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Input(_) => 2,
            Error::Numerical(_) | Error::Io { .. } => 3,
            Error::Interrupted => 130,
        }
    }
}

/// `Result` with the library's [`Error`] as the default error type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod compact_tests {
    use super::compact_numbers;

    #[test]
    fn long_decimals_become_shortest_exponent_form() {
        let tiny = format!("must be >= 0, got {}", -1e-308);
        assert!(tiny.len() > 300);
        assert_eq!(compact_numbers(&tiny), "must be >= 0, got -1e-308");
        assert_eq!(
            compact_numbers(&format!("got {} after 2", 1e300)),
            "got 1e+300 after 2"
        );
        let keep = "step 10000 of 1.5, seed 18446744073709551615, v2.0.1";
        assert_eq!(compact_numbers(keep), keep);
    }
}
