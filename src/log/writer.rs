//! [`LogWriter`]: writes a truthsim MCAP log from plain data (`docs/log-format.md`).
//!
//! Owns the write side of the log contract: channels and schemas, log_time = publish_time =
//! step · dt_ns, deterministic per-channel sequence numbers, the finiteness guard in front of
//! every JSON number, metadata and attachments, and crash safety (temporary sibling file,
//! explicit `finish`, fsync, rename). It computes no statistics and knows nothing of the engine.
//!
//! # Crash safety
//! Everything goes to a temporary sibling `.<name>.tmp-<pid>-<k>` of the final path. Only
//! [`LogWriter::finish`] — which writes `truthsim.run_status`, calls the mcap writer's `finish()`
//! and propagates its error, flushes, fsyncs and then renames — makes the final path appear; until
//! then an existing file at the final path is untouched. A writer dropped without `finish` (an
//! error path, a panic) deletes its temporary file; a killed process leaves only the temporary
//! file, never a file at the final path, let alone one that claims `complete`.
//!
//! # Determinism
//! The bytes of the file depend only on the calls made: no wall-clock time anywhere (attachment
//! `log_time` and `create_time` are 0), per-channel sequence numbers count from 0, channels are
//! created in first-use order, every map is ordered. The batch writers (`write_*_all`) encode on
//! the ambient rayon pool and emit in order: the same bytes as one call per message. zstd output
//! is identical for any compression thread count ≥ 1 (measured in the tests); 0 threads
//! (compression on the calling thread) gives other, equally deterministic, bytes.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use mcap::records::{MessageHeader, Metadata};
use serde::Serialize;

use super::AcceptanceRecord;
use super::metadata::{self, AcceptanceSummary, RunConfig, Status, f64_text};
use super::schema::{self, MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::error::{Error, InputError, NumericalError, Result};

/// Tuning of the writer; none of it changes what a reader gets back.
#[derive(Debug, Clone, PartialEq)]
pub struct LogOptions {
    /// zstd worker threads. The mcap crate defaults to one per physical core; the default here is
    /// 2: with MiB-sized chunks zstd splits a chunk into a few jobs, so two workers compress while
    /// the caller keeps encoding (with 1 MiB chunks and one worker, measured, compression did
    /// not overlap encoding at all). 0 compresses on the calling thread.
    pub compression_threads: u32,
    /// zstd level (0 = zstd's default, 3). Level 1 is about as small for these logs and faster.
    pub compression_level: u32,
    /// Target uncompressed chunk size in bytes: what the writer buffers before compressing
    /// (default 2 MiB, so a long run's writer holds little; readers such as Foxglove load a chunk
    /// at a time; 2, 8 and 32 MiB cost the same CPU, `docs/performance.md`).
    pub chunk_size: u64,
}

impl Default for LogOptions {
    fn default() -> Self {
        LogOptions {
            compression_threads: 2,
            compression_level: 1,
            chunk_size: 2 << 20,
        }
    }
}

/// At most this many numbers per `/checkpoints/samples` message (blocks of whole runs).
pub const SAMPLE_NUMBERS_PER_MESSAGE: usize = 8192;

/// Runs per `/checkpoints/samples` message for `n` states; blocks start at multiples of it.
pub fn sample_runs_per_message(n: usize) -> usize {
    (SAMPLE_NUMBERS_PER_MESSAGE / n.max(1)).max(1)
}

/// The fixed topics (kept runs have one topic each, see [`schema::run_topic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fixed {
    Analytic,
    Ensemble,
    Measurements,
    CheckpointMoments,
    CheckpointJoint,
    CheckpointSamples,
    Acceptance,
}

impl Fixed {
    const COUNT: usize = 7;

    fn topic(self) -> &'static str {
        match self {
            Fixed::Analytic => schema::TOPIC_ANALYTIC,
            Fixed::Ensemble => schema::TOPIC_ENSEMBLE,
            Fixed::Measurements => schema::TOPIC_MEASUREMENTS,
            Fixed::CheckpointMoments => schema::TOPIC_CHECKPOINT_MOMENTS,
            Fixed::CheckpointJoint => schema::TOPIC_CHECKPOINT_JOINT,
            Fixed::CheckpointSamples => schema::TOPIC_CHECKPOINT_SAMPLES,
            Fixed::Acceptance => schema::TOPIC_ACCEPTANCE,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Channel {
    id: u16,
    sequence: u32,
}

#[derive(Serialize)]
struct MomentsMsg<'a> {
    t: f64,
    step: u64,
    runs: u64,
    mean: &'a [f64],
    std: &'a [f64],
    cov: &'a [f64],
}

#[derive(Serialize)]
struct RunStateMsg<'a> {
    t: f64,
    step: u64,
    run: u64,
    x: &'a [f64],
    #[serde(skip_serializing_if = "Option::is_none")]
    y: Option<&'a [f64]>,
}

#[derive(Serialize)]
struct JointMsg<'a> {
    t: f64,
    step: u64,
    runs: u64,
    steps: &'a [u64],
    mean: &'a [f64],
    cov: &'a [f64],
}

#[derive(Serialize)]
struct SamplesMsg<'a> {
    t: f64,
    step: u64,
    first_run: u64,
    runs: u64,
    x: &'a [f64],
}

#[derive(Serialize)]
struct AcceptanceMsg<'a> {
    test: &'a str,
    state: i64,
    step: u64,
    statistic: f64,
    dof: f64,
    p_value: f64,
    p_adjusted: f64,
    passed: bool,
}

struct PendingSamples {
    step: u64,
    first_run: u64,
    x: Vec<f64>,
}

type McapFile = mcap::Writer<BufWriter<LogFile>>;

/// Bytes appended to the log between two requests to start writing them to disk.
const WRITEBACK_BYTES: u64 = 2 << 20;

/// The temporary log file with early write-back: whenever [`WRITEBACK_BYTES`] more have been
/// appended, the kernel is asked to start writing them out (Linux `sync_file_range`, which does
/// not wait), so the fsync in [`LogWriter::finish`] waits for the last few MiB only instead of
/// the whole file (W2, 4.5 MB: 3.4 ms → 0.5 ms). Advisory: errors are ignored here and any real
/// failure is reported by that fsync.
struct LogFile {
    file: File,
    pos: u64,
    /// Highest offset written so far, and how far write-back has been started.
    end: u64,
    started: u64,
}

impl LogFile {
    fn new(file: File) -> Self {
        LogFile {
            file,
            pos: 0,
            end: 0,
            started: 0,
        }
    }

    fn start_writeback(&mut self) {
        if self.end - self.started < WRITEBACK_BYTES {
            return;
        }
        crate::platform::start_writeback(&self.file, self.started, self.end - self.started);
        self.started = self.end;
    }
}

impl io::Write for LogFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.file.write(buf)?;
        self.pos += n as u64;
        self.end = self.end.max(self.pos);
        self.start_writeback();
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl io::Seek for LogFile {
    fn seek(&mut self, to: io::SeekFrom) -> io::Result<u64> {
        self.pos = self.file.seek(to)?;
        Ok(self.pos)
    }
}

/// Writes one run's log. See the module docs for the crash-safety and determinism contract.
pub struct LogWriter {
    /// `None` only after `finish` took it.
    mcap: Option<McapFile>,
    final_path: PathBuf,
    temp_path: PathBuf,
    config: RunConfig,
    /// Schema ids, indexed like [`schema::ALL`].
    schema_ids: [Option<u16>; schema::ALL.len()],
    fixed: [Option<Channel>; Fixed::COUNT],
    runs: BTreeMap<u64, Channel>,
    /// Schema-less channels ([`LogWriter::write_raw`]).
    raw: BTreeMap<&'static str, Channel>,
    /// The design filters' topics, by name.
    named: BTreeMap<String, Channel>,
    attachments: BTreeMap<String, Vec<u8>>,
    acceptance_written: bool,
    /// A partial `/checkpoints/samples` block waiting for the rest of its runs.
    pending: Option<PendingSamples>,
    /// Reused JSON buffer and std scratch: no allocation per message once warm.
    json: Vec<u8>,
    std: Vec<f64>,
    renamed: bool,
    /// The last step an interrupted run covers, when fewer than the config's.
    steps_completed: Option<u64>,
}

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// The temporary files of the logs being written, so a process that must end at once (a second
/// Ctrl-C, a phase that does not stop in time) removes them first ([`exit_removing_unfinished`]).
/// A log's rename to its final path happens under this lock.
static UNFINISHED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn unfinished() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    UNFINISHED
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Removes the temporary file of every log not finished yet and ends the process with `code`:
/// what is left is the logs already finished, never a half-written one. (Holds the lock until
/// the end, so no log is renamed meanwhile.)
pub fn exit_removing_unfinished(code: i32) -> ! {
    let temps = unfinished();
    for p in temps.iter() {
        let _ = fs::remove_file(p);
    }
    std::process::exit(code)
}

fn mcap_error(context: String, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io(context, io),
        other => Error::io(context, io::Error::other(other)),
    }
}

/// Refuses NaN/±∞ (serde_json would write `null`, which is not a number).
fn finite(xs: &[f64], field: &str, context: impl FnOnce() -> String) -> Result<(), NumericalError> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(NumericalError::new(
            context(),
            format!(
                "{field}[{i}] is {}; the log holds finite numbers only",
                xs[i]
            ),
        )),
    }
}

/// A generous size of one f64 in the log's JSON (ryu's shortest form is at most 24 bytes, the
/// comma one more; typical values take 18–22).
const JSON_BYTES_PER_NUMBER: usize = 25;

/// Capacity the reused JSON buffer keeps after an unusually large message.
const JSON_KEEP_BYTES: usize = 1 << 20;

/// Serializes `msg` into the reused buffer `json`.
fn to_json<T: Serialize>(json: &mut Vec<u8>, msg: &T) {
    json.clear();
    serde_json::to_writer(json, msg).expect("finite plain data serializes");
}

/// Media type of an attachment, from its file name.
fn media_type(name: &str) -> &'static str {
    match Path::new(name).extension().and_then(|e| e.to_str()) {
        Some("toml") => "application/toml",
        Some("csv") => "text/csv",
        Some("json") => "application/json",
        Some("txt") => "text/plain",
        _ => "application/octet-stream",
    }
}

/// One epoch of a moments topic, for the batch writers
/// ([`LogWriter::write_ensemble_all`], [`LogWriter::write_analytic_all`]).
#[derive(Debug, Clone, Copy)]
pub struct MomentsAt<'a> {
    /// The epoch index k; the message's log_time is k · dt_ns.
    pub step: u64,
    /// 0 for the analytic side.
    pub runs: u64,
    /// dim entries.
    pub mean: &'a [f64],
    /// dim·dim entries, row-major.
    pub cov: &'a [f64],
}

/// Checks one moments record and encodes it as JSON into `json` (`std` is scratch).
/// Encoded messages of one piece of a batch: their bytes back to back, each message's end, and
/// the error that stopped the piece, if any (the messages before an invalid record are kept).
type Piece = (Vec<u8>, Vec<usize>, Option<Error>);

/// Messages per parallel piece of a batch, and pieces per window.
const PIECE: usize = 256;
const WINDOW: usize = 16 * PIECE;

fn encode_moments(
    config: &RunConfig,
    which: Fixed,
    dim: usize,
    at: &MomentsAt<'_>,
    std: &mut Vec<f64>,
    json: &mut Vec<u8>,
) -> Result<()> {
    let MomentsAt {
        step,
        runs,
        mean,
        cov,
    } = *at;
    let topic = which.topic();
    assert_eq!(
        mean.len(),
        dim,
        "{topic}: mean has {} entries, expected {dim}",
        mean.len()
    );
    assert_eq!(
        cov.len(),
        dim * dim,
        "{topic}: cov has {} entries, expected {}",
        cov.len(),
        dim * dim
    );
    assert!(
        which == Fixed::Analytic || runs >= 2,
        "{topic}: a sample covariance needs at least 2 runs, got {runs}"
    );
    assert!(
        step <= config.steps,
        "step {step} is beyond the last step {} of the run",
        config.steps
    );
    let context = || format!("log {topic} at step {step}");
    finite(mean, "mean", context)?;
    finite(cov, "cov", context)?;
    if let Some(i) = (0..dim).find(|&i| cov[i * dim + i] < 0.0) {
        let var = f64_text(cov[i * dim + i]);
        return Err(NumericalError::new(
            context(),
            format!("variance cov[{i}][{i}] = {var} is negative"),
        )
        .into());
    }
    std.clear();
    std.extend((0..dim).map(|i| cov[i * dim + i].sqrt()));
    let msg = MomentsMsg {
        t: config.time(step),
        step,
        runs,
        mean,
        std,
        cov,
    };
    to_json(json, &msg);
    Ok(())
}

impl LogWriter {
    /// Starts a log that [`finish`](Self::finish) will put at `final_path`, with default
    /// [`LogOptions`]. Writes `truthsim.run_config` first.
    pub fn create(final_path: impl AsRef<Path>, config: &RunConfig) -> Result<LogWriter> {
        Self::create_with(final_path, config, &LogOptions::default())
    }

    /// [`create`](Self::create) with explicit options.
    pub fn create_with(
        final_path: impl AsRef<Path>,
        config: &RunConfig,
        options: &LogOptions,
    ) -> Result<LogWriter> {
        let final_path = final_path.as_ref().to_path_buf();
        let shown = final_path.display().to_string();
        config.check().map_err(|e| e.in_file(&shown))?;
        let name = match final_path.file_name().and_then(|n| n.to_str()) {
            Some(n) if !final_path.is_dir() => n.to_string(),
            _ => {
                return Err(InputError::at("", "is not a file path for the log")
                    .in_file(&shown)
                    .into());
            }
        };
        let dir = match final_path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let k = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let temp_path = dir.join(format!(".{name}.tmp-{}-{k}", std::process::id()));
        // Registered before it exists, so a process ended at once never leaves it behind.
        unfinished().push(temp_path.clone());
        let file = File::create(&temp_path).map_err(|e| {
            unfinished().retain(|p| p != &temp_path);
            Error::io(
                format!(
                    "creating the temporary log {} for {shown}",
                    temp_path.display()
                ),
                e,
            )
        })?;
        let write_options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(options.compression_threads)
            .compression_level(options.compression_level)
            .chunk_size(Some(options.chunk_size))
            .library(format!(
                "truthsim/{} (mcap-rust/{})",
                env!("CARGO_PKG_VERSION"),
                mcap::VERSION
            ));
        let mut writer = LogWriter {
            mcap: None,
            final_path,
            temp_path,
            config: config.clone(),
            schema_ids: [None; schema::ALL.len()],
            fixed: [None; Fixed::COUNT],
            runs: BTreeMap::new(),
            raw: BTreeMap::new(),
            named: BTreeMap::new(),
            attachments: BTreeMap::new(),
            acceptance_written: false,
            pending: None,
            json: Vec::with_capacity(4096),
            std: Vec::with_capacity(config.n().max(config.m())),
            renamed: false,
            steps_completed: None,
        };
        // From here on `writer`'s Drop removes the temporary file on any error.
        let mcap = write_options
            .create(BufWriter::with_capacity(1 << 16, LogFile::new(file)))
            .map_err(|e| writer.err("starting", e))?;
        writer.mcap = Some(mcap);
        writer.metadata(metadata::RUN_CONFIG, config.to_metadata())?;
        Ok(writer)
    }

    /// The configuration this log was created with.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    /// The path the log gets on a successful [`finish`](Self::finish).
    pub fn final_path(&self) -> &Path {
        &self.final_path
    }

    fn err(&self, what: &str, e: mcap::McapError) -> Error {
        mcap_error(
            format!(
                "{what} the log {} (writing {})",
                self.final_path.display(),
                self.temp_path.display()
            ),
            e,
        )
    }

    fn mcap(&mut self) -> &mut McapFile {
        self.mcap
            .as_mut()
            .expect("the mcap writer lives until finish")
    }

    fn metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<()> {
        let record = Metadata {
            name: name.to_string(),
            metadata: map,
        };
        let r = self.mcap().write_metadata(&record);
        r.map_err(|e| self.err("writing metadata to", e))
    }

    /// The id of `topic`'s schema, adding the schema on first use.
    fn schema_id(&mut self, topic: &str) -> Result<u16> {
        let name = schema::schema_of(topic).expect("the writer writes truthsim topics only");
        let k = schema::ALL
            .iter()
            .position(|(n, _)| *n == name)
            .expect("every schema is in schema::ALL");
        if let Some(id) = self.schema_ids[k] {
            return Ok(id);
        }
        let text = schema::ALL[k].1;
        let r = self
            .mcap()
            .add_schema(name, SCHEMA_ENCODING, text.as_bytes());
        let id = r.map_err(|e| self.err("adding a schema to", e))?;
        self.schema_ids[k] = Some(id);
        Ok(id)
    }

    fn add_channel(&mut self, topic: &str) -> Result<Channel> {
        let schema_id = self.schema_id(topic)?;
        let r = self
            .mcap()
            .add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new());
        let id = r.map_err(|e| self.err("adding a channel to", e))?;
        Ok(Channel { id, sequence: 0 })
    }

    fn log_time(&self, step: u64) -> u64 {
        assert!(
            step <= self.config.steps,
            "step {step} is beyond the last step {} of the run",
            self.config.steps
        );
        step * self.config.dt_ns
    }

    /// Writes `self.json` as the next message of `channel` at `step`.
    fn emit(&mut self, channel: &mut Channel, step: u64) -> Result<()> {
        let json = std::mem::take(&mut self.json);
        let r = self.emit_bytes(channel, step, &json);
        self.json = json;
        r
    }

    /// Writes `data` as the next message of `channel` at `step`.
    fn emit_bytes(&mut self, channel: &mut Channel, step: u64, data: &[u8]) -> Result<()> {
        let log_time = self.log_time(step);
        let header = MessageHeader {
            channel_id: channel.id,
            sequence: channel.sequence,
            log_time,
            publish_time: log_time,
        };
        channel.sequence = channel.sequence.wrapping_add(1);
        let mcap = self
            .mcap
            .as_mut()
            .expect("the mcap writer lives until finish");
        match mcap.write_to_known_channel(&header, data) {
            Ok(()) => Ok(()),
            Err(e) => Err(self.err("writing a message to", e)),
        }
    }

    fn emit_fixed(&mut self, which: Fixed, step: u64) -> Result<()> {
        let mut channel = match self.fixed[which as usize] {
            Some(c) => c,
            None => self.add_channel(which.topic())?,
        };
        let r = self.emit(&mut channel, step);
        self.fixed[which as usize] = Some(channel);
        r
    }

    /// Moments message on a fixed topic; `dim` is n (states) or m (measurements).
    fn moments(
        &mut self,
        which: Fixed,
        dim: usize,
        step: u64,
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        let at = MomentsAt {
            step,
            runs,
            mean,
            cov,
        };
        encode_moments(&self.config, which, dim, &at, &mut self.std, &mut self.json)?;
        self.emit_fixed(which, step)
    }

    /// Many moments messages on one fixed topic, in order: the same bytes as writing them one
    /// by one, but the JSON is encoded on the ambient rayon pool (a window of messages at a
    /// time, so memory stays bounded), and the first invalid record in order is the error.
    fn moments_all(&mut self, which: Fixed, dim: usize, epochs: &[MomentsAt<'_>]) -> Result<()> {
        use rayon::prelude::*;
        // Encoding only reads the run config; a copy lets it go on while `self` writes.
        let config = self.config.clone();
        let encode = |window: &[MomentsAt<'_>]| -> Vec<Piece> {
            window
                .par_chunks(PIECE)
                .map(|piece| {
                    let (mut json, mut std) = (Vec::new(), Vec::new());
                    let mut bytes = Vec::new();
                    let mut ends = Vec::with_capacity(piece.len());
                    for at in piece {
                        if let Err(e) = encode_moments(&config, which, dim, at, &mut std, &mut json)
                        {
                            return (bytes, ends, Some(e));
                        }
                        bytes.extend_from_slice(&json);
                        ends.push(bytes.len());
                    }
                    (bytes, ends, None)
                })
                .collect()
        };
        // A pipeline of windows: window w + 1 is encoded while window w is written.
        let mut windows = epochs.chunks(WINDOW);
        let mut current = windows.next().map(|w| (w, encode(w)));
        while let Some((window, pieces)) = current.take() {
            let following = windows.next();
            let (next, written) = rayon::join(
                || following.map(|w| (w, encode(w))),
                || self.write_pieces(which, window, pieces),
            );
            written?;
            current = next;
        }
        Ok(())
    }

    /// Writes encoded pieces of `window` in order, up to the first record that failed to encode
    /// (whose error is returned): what writing the records one by one leaves.
    fn write_pieces(
        &mut self,
        which: Fixed,
        window: &[MomentsAt<'_>],
        pieces: Vec<Piece>,
    ) -> Result<()> {
        for ((bytes, ends, error), ats) in pieces.into_iter().zip(window.chunks(PIECE)) {
            if !ends.is_empty() {
                let mut channel = match self.fixed[which as usize] {
                    Some(c) => c,
                    None => self.add_channel(which.topic())?,
                };
                let mut start = 0;
                let mut r = Ok(());
                for (&end, at) in ends.iter().zip(ats) {
                    r = self.emit_bytes(&mut channel, at.step, &bytes[start..end]);
                    if r.is_err() {
                        break;
                    }
                    start = end;
                }
                self.fixed[which as usize] = Some(channel);
                r?;
            }
            if let Some(e) = error {
                return Err(e);
            }
        }
        Ok(())
    }

    /// `/analytic/moments` at `step`: the propagated mean μ_k (n) and covariance P_k (n·n,
    /// row-major); `runs` = 0, `std` = sqrt(diag P).
    pub fn write_analytic(&mut self, step: u64, mean: &[f64], cov: &[f64]) -> Result<()> {
        let n = self.config.n();
        self.moments(Fixed::Analytic, n, step, 0, mean, cov)
    }

    /// `/ensemble/moments` at `step`: sample mean and unbiased sample covariance over `runs` runs.
    pub fn write_ensemble(
        &mut self,
        step: u64,
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        let n = self.config.n();
        self.moments(Fixed::Ensemble, n, step, runs, mean, cov)
    }

    /// [`write_analytic`](Self::write_analytic) for many epochs in order (the same bytes),
    /// encoded in parallel.
    pub fn write_analytic_all(&mut self, epochs: &[MomentsAt<'_>]) -> Result<()> {
        let n = self.config.n();
        self.moments_all(Fixed::Analytic, n, epochs)
    }

    /// [`write_ensemble`](Self::write_ensemble) for many epochs in order (the same bytes),
    /// encoded in parallel.
    pub fn write_ensemble_all(&mut self, epochs: &[MomentsAt<'_>]) -> Result<()> {
        let n = self.config.n();
        self.moments_all(Fixed::Ensemble, n, epochs)
    }

    /// `/measurements/moments` at `step`: sample mean (m) and covariance (m·m) of y over `runs`.
    pub fn write_measurement_moments(
        &mut self,
        step: u64,
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        let m = self.config.m();
        assert!(
            m > 0,
            "write_measurement_moments without a measurement model"
        );
        self.moments(Fixed::Measurements, m, step, runs, mean, cov)
    }

    /// Records that an interrupted run covers the steps 0 ..= `steps` only (a time prefix of
    /// the run config's); written into `truthsim.run_status` by an interrupted [`finish`].
    ///
    /// [`finish`]: Self::finish
    pub fn set_steps_completed(&mut self, steps: u64) {
        self.steps_completed = (steps < self.config.steps).then_some(steps);
    }

    /// `/checkpoints/moments` at checkpoint `step`: the same numbers as the ensemble moments there,
    /// recorded whatever the decimation of `/ensemble/moments`.
    pub fn write_checkpoint(
        &mut self,
        step: u64,
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        assert!(
            self.config.checkpoints.contains(&step),
            "step {step} is not a checkpoint of the run config"
        );
        let n = self.config.n();
        self.moments(Fixed::CheckpointMoments, n, step, runs, mean, cov)
    }

    /// `/checkpoints/joint`: stacked sample mean (C·n) and covariance ((C·n)², row-major) of the
    /// states at the checkpoint `steps` (one of `config.joint_checkpoints`), over `runs` runs.
    /// Logged at the last step of the set.
    pub fn write_joint(
        &mut self,
        steps: &[u64],
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        assert!(
            self.config.joint_checkpoints.iter().any(|s| s == steps),
            "checkpoint set {steps:?} is not one of the run config's joint_checkpoints"
        );
        let d = steps.len() * self.config.n();
        assert_eq!(
            mean.len(),
            d,
            "joint mean has {} entries, expected {d}",
            mean.len()
        );
        assert_eq!(
            cov.len(),
            d * d,
            "joint cov has {} entries, expected {}",
            cov.len(),
            d * d
        );
        assert!(
            runs >= 2,
            "joint: a sample covariance needs at least 2 runs, got {runs}"
        );
        let step = *steps.iter().max().expect("a joint set has steps");
        let context = || format!("log {} {steps:?}", schema::TOPIC_CHECKPOINT_JOINT);
        finite(mean, "mean", context)?;
        finite(cov, "cov", context)?;
        let msg = JointMsg {
            t: self.config.time(step),
            step,
            runs,
            steps,
            mean,
            cov,
        };
        // The stack is the one large message of a run ((C·n)² numbers: 1.4 M at n = 100 over
        // 12 checkpoints): sized up front rather than by doubling, and released afterwards.
        self.json.clear();
        self.json
            .reserve(JSON_BYTES_PER_NUMBER * (mean.len() + cov.len()) + 256);
        to_json(&mut self.json, &msg);
        let r = self.emit_fixed(Fixed::CheckpointJoint, step);
        self.json.shrink_to(JSON_KEEP_BYTES);
        r
    }

    /// `/checkpoints/samples` at checkpoint `step`: raw states of runs `first_run ..` (`x` is
    /// runs × n, row-major), all within the bounded sample `0..config.sample_runs`. Messages hold
    /// the aligned blocks of runs `[j·B, (j+1)·B)`, B = [`sample_runs_per_message`]: the writer
    /// buffers partial blocks, so the messages do not depend on how the caller splits its calls
    /// (consecutive calls for one step continue a block; anything else flushes it).
    pub fn write_samples(&mut self, step: u64, first_run: u64, x: &[f64]) -> Result<()> {
        assert!(
            self.config.checkpoints.contains(&step),
            "step {step} is not a checkpoint of the run config"
        );
        let n = self.config.n();
        assert!(
            !x.is_empty() && x.len().is_multiple_of(n),
            "samples: {} numbers is not a whole number of {n}-state runs",
            x.len()
        );
        let runs = (x.len() / n) as u64;
        assert!(
            first_run + runs <= self.config.sample_runs,
            "samples: runs {first_run}..{} exceed sample_runs = {}",
            first_run + runs,
            self.config.sample_runs
        );
        finite(x, "x", || {
            format!(
                "log {} at step {step}, runs from {first_run}",
                schema::TOPIC_CHECKPOINT_SAMPLES
            )
        })?;
        let continues = self
            .pending
            .as_ref()
            .is_some_and(|p| p.step == step && p.first_run + (p.x.len() / n) as u64 == first_run);
        if !continues {
            self.flush_samples()?;
            self.pending = Some(PendingSamples {
                step,
                first_run,
                x: Vec::with_capacity(x.len().min(SAMPLE_NUMBERS_PER_MESSAGE)),
            });
        }
        let mut p = self.pending.take().expect("set above");
        p.x.extend_from_slice(x);
        let block = sample_runs_per_message(n) as u64;
        let result = loop {
            let boundary = (p.first_run / block + 1) * block;
            let have = (p.x.len() / n) as u64;
            if p.first_run + have < boundary {
                break Ok(());
            }
            let k = (boundary - p.first_run) as usize * n;
            if let Err(e) = self.emit_samples(p.step, p.first_run, &p.x[..k]) {
                break Err(e);
            }
            p.x.drain(..k);
            p.first_run = boundary;
        };
        self.pending = Some(p);
        result
    }

    /// Writes the buffered partial sample block, if any.
    fn flush_samples(&mut self) -> Result<()> {
        match self.pending.take() {
            Some(p) if !p.x.is_empty() => self.emit_samples(p.step, p.first_run, &p.x),
            _ => Ok(()),
        }
    }

    fn emit_samples(&mut self, step: u64, first_run: u64, x: &[f64]) -> Result<()> {
        let msg = SamplesMsg {
            t: self.config.time(step),
            step,
            first_run,
            runs: (x.len() / self.config.n()) as u64,
            x,
        };
        to_json(&mut self.json, &msg);
        self.emit_fixed(Fixed::CheckpointSamples, step)
    }

    /// `/runs/<run>/state` at `step`: the state `x` (n) and, at measurement epochs, `y` (m).
    pub fn write_run_state(
        &mut self,
        run: u64,
        step: u64,
        x: &[f64],
        y: Option<&[f64]>,
    ) -> Result<()> {
        let n = self.config.n();
        assert_eq!(
            x.len(),
            n,
            "run {run}: x has {} entries, expected {n}",
            x.len()
        );
        assert!(
            run < self.config.keep_runs,
            "run {run} is not a kept run (keep_runs = {})",
            self.config.keep_runs
        );
        let context = || format!("log {} at step {step}", schema::run_topic(run));
        finite(x, "x", context)?;
        if let Some(y) = y {
            let m = self.config.m();
            assert_eq!(
                y.len(),
                m,
                "run {run}: y has {} entries, expected {m}",
                y.len()
            );
            finite(y, "y", context)?;
        }
        let msg = RunStateMsg {
            t: self.config.time(step),
            step,
            run,
            x,
            y,
        };
        to_json(&mut self.json, &msg);
        let mut channel = match self.runs.get(&run) {
            Some(c) => *c,
            None => self.add_channel(&schema::run_topic(run))?,
        };
        let r = self.emit(&mut channel, step);
        self.runs.insert(run, channel);
        r
    }

    /// A `/runs/<run>/state` message already encoded by a truthsim writer with the same run
    /// config (what a merge copies from a shard log): the bytes as they are, at `step`.
    pub fn write_run_state_bytes(&mut self, run: u64, step: u64, payload: &[u8]) -> Result<()> {
        assert!(
            run < self.config.keep_runs,
            "run {run} is not a kept run (keep_runs = {})",
            self.config.keep_runs
        );
        let mut channel = match self.runs.get(&run) {
            Some(c) => *c,
            None => self.add_channel(&schema::run_topic(run))?,
        };
        let r = self.emit_bytes(&mut channel, step, payload);
        self.runs.insert(run, channel);
        r
    }

    /// A message of a design filter's topic `/filter/<f>/…` (`docs/log-format.md`, "Design filters") at
    /// `step`: `numbers` are checked finite first (JSON cannot hold NaN), then `msg` is written.
    ///
    /// # Errors
    /// A non-finite number; the file's I/O errors.
    pub fn write_filter<T: Serialize>(
        &mut self,
        topic: &str,
        step: u64,
        msg: &T,
        numbers: &[&[f64]],
    ) -> Result<()> {
        for xs in numbers {
            finite(xs, "value", || format!("log {topic} at step {step}"))?;
        }
        let mut json = std::mem::take(&mut self.json);
        to_json(&mut json, msg);
        let r = self.emit_filter(topic, step, &json);
        self.json = json;
        r
    }

    /// Many [`write_filter`](Self::write_filter) messages, `(topic, step, message, its
    /// numbers)` in order: the same bytes as writing them one by one, the JSON encoded on the
    /// ambient rayon pool (the checkpoint samples of the filters are large); a non-finite
    /// number writes nothing.
    ///
    /// # Errors
    /// As [`write_filter`](Self::write_filter).
    pub fn write_filter_all<T: Serialize + Sync>(
        &mut self,
        msgs: &[(String, u64, T, Vec<&[f64]>)],
    ) -> Result<()> {
        use rayon::prelude::*;
        for (topic, step, _, numbers) in msgs {
            for xs in numbers {
                finite(xs, "value", || format!("log {topic} at step {step}"))?;
            }
        }
        let encoded: Vec<Vec<u8>> = msgs
            .par_iter()
            .map(|(_, _, m, _)| {
                let mut json = Vec::new();
                to_json(&mut json, m);
                json
            })
            .collect();
        for ((topic, step, _, _), json) in msgs.iter().zip(&encoded) {
            self.emit_filter(topic, *step, json)?;
        }
        Ok(())
    }

    /// Emits the encoded message `json` on the filter topic `topic` (its channel made on first
    /// use).
    fn emit_filter(&mut self, topic: &str, step: u64, json: &[u8]) -> Result<()> {
        if let Some(mut channel) = self.named.get(topic).copied() {
            let r = self.emit_bytes(&mut channel, step, json);
            if let Some(c) = self.named.get_mut(topic) {
                *c = channel;
            }
            return r;
        }
        assert!(
            schema::parse_filter_topic(topic).is_some() && schema::schema_of(topic).is_some(),
            "{topic} is not a filter topic"
        );
        let mut channel = self.add_channel(topic)?;
        let r = self.emit_bytes(&mut channel, step, json);
        self.named.insert(topic.to_string(), channel);
        r
    }

    /// The design filters' metadata record ([`metadata::FILTERS`]).
    ///
    /// # Errors
    /// The file's I/O errors.
    pub fn write_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<()> {
        assert_eq!(
            name,
            metadata::FILTERS,
            "the writer's other records have their own calls"
        );
        self.metadata(name, map)
    }

    /// A moments message (`truthsim.Moments`) on a design filter's topic.
    ///
    /// # Errors
    /// As [`write_filter`](Self::write_filter); a negative variance.
    pub fn write_filter_moments(
        &mut self,
        topic: &str,
        step: u64,
        runs: u64,
        mean: &[f64],
        cov: &[f64],
    ) -> Result<()> {
        let d = mean.len();
        assert_eq!(cov.len(), d * d, "{topic}: cov is not {d}×{d}");
        if let Some(i) = (0..d).find(|&i| cov[i * d + i] < 0.0) {
            return Err(NumericalError::new(
                format!("log {topic} at step {step}"),
                format!(
                    "variance cov[{i}][{i}] = {} is negative",
                    f64_text(cov[i * d + i])
                ),
            )
            .into());
        }
        let std: Vec<f64> = (0..d).map(|i| cov[i * d + i].sqrt()).collect();
        let msg = MomentsMsg {
            t: self.config.time(step),
            step,
            runs,
            mean,
            std: &std,
            cov,
        };
        self.write_filter(topic, step, &msg, &[mean, cov])
    }

    /// A record of a schema-less channel `topic` with message encoding `encoding` at `step`
    /// (the shard records of `docs/log-format.md`; the reader lists such topics and skips
    /// them).
    pub fn write_raw(
        &mut self,
        topic: &'static str,
        encoding: &'static str,
        step: u64,
        payload: &[u8],
    ) -> Result<()> {
        let mut channel = match self.raw.get(topic) {
            Some(c) => *c,
            None => {
                let r = self
                    .mcap()
                    .add_channel(0, topic, encoding, &BTreeMap::new());
                let id = r.map_err(|e| self.err("adding a channel to", e))?;
                Channel { id, sequence: 0 }
            }
        };
        let r = self.emit_bytes(&mut channel, step, payload);
        self.raw.insert(topic, channel);
        r
    }

    /// `/acceptance/results` (one message per test, at its step) and the `truthsim.acceptance`
    /// metadata. Called at most once.
    pub fn write_acceptance(
        &mut self,
        results: &[AcceptanceRecord],
        summary: &AcceptanceSummary,
    ) -> Result<()> {
        assert!(!self.acceptance_written, "write_acceptance called twice");
        let shown = self.final_path.display().to_string();
        summary.check().map_err(|e| e.in_file(&shown))?;
        for r in results {
            let n = self.config.index_bound(&r.test) as i64;
            assert!(
                (-1..n).contains(&r.state),
                "acceptance `{}`: state {} is not −1 or an index < {n}",
                r.test,
                r.state
            );
            let context = || {
                format!(
                    "log {} `{}` at step {}",
                    schema::TOPIC_ACCEPTANCE,
                    r.test,
                    r.step
                )
            };
            finite(
                &[r.statistic, r.dof, r.p_value, r.p_adjusted],
                "[statistic, dof, p_value, p_adjusted]",
                context,
            )?;
            for (name, p) in [("p_value", r.p_value), ("p_adjusted", r.p_adjusted)] {
                if !(0.0..=1.0).contains(&p) {
                    return Err(NumericalError::new(
                        context(),
                        format!("{name} = {} is not in [0, 1]", f64_text(p)),
                    )
                    .into());
                }
            }
            let msg = AcceptanceMsg {
                test: &r.test,
                state: r.state,
                step: r.step,
                statistic: r.statistic,
                dof: r.dof,
                p_value: r.p_value,
                p_adjusted: r.p_adjusted,
                passed: r.passed,
            };
            to_json(&mut self.json, &msg);
            self.emit_fixed(Fixed::Acceptance, r.step)?;
        }
        self.acceptance_written = true;
        self.metadata(metadata::ACCEPTANCE, summary.to_metadata())
    }

    /// Attaches a file (`scenario.toml`, a CSV profile it references) with log_time and
    /// create_time 0. Attaching the same name twice with the same bytes is a no-op; with other
    /// bytes it is an input error.
    pub fn attach(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        if name.is_empty() {
            return Err(InputError::at("attachments", "an attachment needs a name").into());
        }
        if let Some(prev) = self.attachments.get(name) {
            if prev.as_slice() == bytes {
                return Ok(());
            }
            return Err(InputError::at(
                "attachments",
                format!("two different files are both named `{name}`"),
            )
            .into());
        }
        let attachment = mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: name.to_string(),
            media_type: media_type(name).to_string(),
            data: bytes.into(),
        };
        let r = self.mcap().attach(&attachment);
        r.map_err(|e| self.err("attaching a file to", e))?;
        self.attachments.insert(name.to_string(), bytes.to_vec());
        Ok(())
    }

    /// Changes where [`finish`](Self::finish) puts the log (e.g. beside an existing good log
    /// when the run was interrupted). The temporary file stays where it is.
    pub fn retarget(&mut self, final_path: impl AsRef<Path>) {
        self.final_path = final_path.as_ref().to_path_buf();
    }

    /// Writes `truthsim.run_status` (last of all metadata), finishes the MCAP (summary, indexes),
    /// flushes, fsyncs and renames the temporary file over the final path. `Interrupted` produces
    /// a valid, indexed log too (it also replaces an existing file at the final path: the user
    /// asked for the run there and the log says it is partial). Any error leaves the final path
    /// untouched and removes the temporary file.
    pub fn finish(mut self, status: Status, runs_completed: u64) -> Result<()> {
        if status != Status::Interrupted {
            self.steps_completed = None;
        }
        self.flush_samples()?;
        self.metadata(
            metadata::RUN_STATUS,
            status.to_metadata(runs_completed, self.steps_completed),
        )?;
        let mut mcap = self
            .mcap
            .take()
            .expect("the mcap writer lives until finish");
        let finished = mcap.finish().map(drop);
        // into_inner does not write: after a failed finish nothing more reaches the file.
        let buffered = mcap.into_inner();
        finished.map_err(|e| self.err("finishing", e))?;
        let temp = self.temp_path.display().to_string();
        let file = buffered
            .into_inner()
            .map_err(|e| Error::io(format!("flushing {temp}"), e.into_error()))?
            .file;
        file.sync_all()
            .map_err(|e| Error::io(format!("syncing {temp}"), e))?;
        drop(file);
        let mut live = unfinished();
        fs::rename(&self.temp_path, &self.final_path).map_err(|e| {
            Error::io(
                format!("renaming {temp} to {}", self.final_path.display()),
                e,
            )
        })?;
        self.renamed = true;
        live.retain(|p| p != &self.temp_path);
        drop(live);
        // Make the rename itself durable. Best effort: some file systems refuse to sync a
        // directory, and the file is complete either way.
        #[cfg(unix)]
        if let Some(dir) = self.final_path.parent() {
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if self.renamed {
            return;
        }
        // Not finished: close the file without writing a summary (mcap's own Drop would finish
        // it) and remove it, so nothing half-written survives under any name.
        if let Some(mcap) = self.mcap.take() {
            drop(mcap.into_inner());
        }
        let _ = fs::remove_file(&self.temp_path);
        unfinished().retain(|p| p != &self.temp_path);
    }
}
