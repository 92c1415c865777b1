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
    pub file: String,
    pub key: String,
    pub reason: String,
}

impl InputError {
    /// An error at `key` with `reason`, file not yet known (the scenario loader fills it in).
    pub fn at(key: impl Into<String>, reason: impl Into<String>) -> Self {
        InputError {
            file: String::new(),
            key: key.into(),
            reason: reason.into(),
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
    pub context: String,
    pub reason: String,
}

impl NumericalError {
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
    #[error("{0}")]
    Input(#[from] InputError),
    #[error("{0}")]
    Numerical(#[from] NumericalError),
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
    #[error("interrupted")]
    Interrupted,
}

impl Error {
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }

    /// The process exit code of SPEC §3.1: 2 bad input, 3 runtime failure, 130 interrupted.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Input(_) => 2,
            Error::Numerical(_) | Error::Io { .. } => 3,
            Error::Interrupted => 130,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
