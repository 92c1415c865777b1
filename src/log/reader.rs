//! [`RunLog`]: reads a truthsim MCAP log back into plain data, and the `inspect` summary.
//!
//! Owns the read side of the log contract: it accepts only a finished (or interrupted) truthsim
//! log and checks what it reads against the run config (lengths, log_time = step · dt_ns,
//! t = step · dt_s, channel encodings and schema names, contiguous sample blocks). Anything else —
//! a foreign file, a truncated file, a damaged chunk, a message that does not match — is an
//! [`InputError`] naming the file and what is wrong; it never panics on bad bytes. It recomputes
//! no statistics.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use mcap::records::{MessageHeader, Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Deserialize;

use super::AcceptanceRecord;
use super::metadata::{self, AcceptanceSummary, RunConfig, Status, f64_text};
use super::schema::{self, MESSAGE_ENCODING};
use crate::error::InputError;
use crate::moments::{Moments, StackedMoments};

/// One epoch of a kept run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunState {
    /// The epoch index k.
    pub step: u64,
    /// t_k = k · dt_s, in seconds.
    pub t: f64,
    /// The run's state x_k, n values in the state units.
    pub x: Vec<f64>,
    /// Present at measurement epochs only.
    pub y: Option<Vec<f64>>,
}

/// A kept run as the log holds it: its index and its epochs in step order.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedRun {
    /// The run index i (its topic is `/runs/<i>/state`).
    pub run: u64,
    /// Its recorded epochs, in ascending step order.
    pub states: Vec<RunState>,
}

/// A design filter's records in a log (`/filter/<name>/…`), each list in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoggedFilter {
    /// `error/moments`: the ensemble's error moments at the recorded epochs.
    pub error: Vec<Moments>,
    /// `analytic/moments`: μ_e, P_e at the recorded epochs.
    pub analytic: Vec<Moments>,
    /// `reported/moments`: the filter's P̂ at the recorded epochs.
    pub reported: Vec<Moments>,
    /// `checkpoints/moments`: the error moments at the checkpoints.
    pub checkpoints: Vec<Moments>,
    /// `checkpoints/innovations`: the innovation moments at the checkpoints that are
    /// measurement epochs.
    pub innovations: Vec<Moments>,
    /// `checkpoints/joint`: the error stacked over every checkpoint.
    pub joint: Option<StackedMoments>,
    /// `checkpoints/samples`: the sample's errors per checkpoint step (runs × m_d, row-major).
    pub samples: Vec<(u64, u64, Vec<f64>)>,
    /// `nees`, at the checkpoints.
    pub nees: Vec<FilterStatistic>,
    /// `nis`, at the checkpoints that are measurement epochs.
    pub nis: Vec<FilterStatistic>,
    /// `consistency`: the NEES and NIS tests with their Holm-adjusted p-values.
    pub consistency: Vec<AcceptanceRecord>,
}

/// A `/filter/<f>/nees` or `/filter/<f>/nis` message.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct FilterStatistic {
    /// t_k.
    pub t: f64,
    /// k.
    pub step: u64,
    /// Runs.
    pub runs: u64,
    /// Mean NEES over the runs (the nees topic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_nees: Option<f64>,
    /// Mean NIS over the runs (the nis topic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_nis: Option<f64>,
    /// Degrees of freedom per run.
    pub dof: u64,
    /// Two-sided p-value against χ²(runs · dof).
    pub p_value: f64,
}

/// The bounded raw sample at one checkpoint, reassembled from its blocks.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedSample {
    /// The checkpoint step k.
    pub step: u64,
    /// t_k = k · dt_s, in seconds.
    pub t: f64,
    /// Runs 0..runs are present.
    pub runs: u64,
    /// runs × n, row-major: `x[r*n + i]` is state i of run r.
    pub x: Vec<f64>,
}

/// An attachment (the scenario text, a profile it references).
#[derive(Debug, Clone, PartialEq)]
pub struct AttachmentData {
    /// The name the scenario uses for it (`scenario.toml`, or a CSV path relative to it).
    pub name: String,
    /// Media type, e.g. `application/toml` or `text/csv`.
    pub media_type: String,
    /// The exact bytes.
    pub data: Vec<u8>,
}

/// A topic of the log, as `inspect` lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicInfo {
    /// Topic name, e.g. `/ensemble/moments`.
    pub topic: String,
    /// Schema name of its channel, e.g. `truthsim.Moments`.
    pub schema: String,
    /// Number of messages on the topic.
    pub messages: u64,
}

/// A whole truthsim log in memory.
#[derive(Debug, Clone)]
pub struct RunLog {
    /// The file it was read from (as given).
    pub path: String,
    /// The effective run configuration (`truthsim.run_config`).
    pub config: RunConfig,
    /// Whether the run completed or was interrupted (`truthsim.run_status`).
    pub status: Status,
    /// Runs that finished and are in the statistics (≤ `config.runs`).
    pub runs_completed: u64,
    /// The last step an interrupted run covers, when it kept fewer steps than its config's
    /// (None: every step).
    pub steps_completed: Option<u64>,
    /// `None` when the run wrote no acceptance results (e.g. interrupted before the tests).
    pub acceptance_summary: Option<AcceptanceSummary>,
    /// The CRCs the file lacks (zero: "not computed" in MCAP): empty for every log truthsim
    /// writes, so anything here means the bytes were changed and cannot be verified
    /// (`check` refuses such a log unless told otherwise).
    pub missing_crcs: Vec<String>,
    /// `/analytic/moments`: μ_k, P_k at the recorded epochs, ascending step, `runs` = 0.
    pub analytic: Vec<Moments>,
    /// `/ensemble/moments`: sample mean and unbiased sample covariance at the recorded epochs,
    /// ascending step.
    pub ensemble: Vec<Moments>,
    /// `/measurements/moments`: sample moments of y = Hx + v at the recorded measurement epochs,
    /// ascending step (empty without a measurement model).
    pub measurements: Vec<Moments>,
    /// `/checkpoints/moments`: the ensemble moments at every acceptance checkpoint, ascending step.
    pub checkpoints: Vec<Moments>,
    /// `/checkpoints/joint`: the stacked moments of each joint-in-time set, in file order.
    pub joint: Vec<StackedMoments>,
    /// `/checkpoints/samples`: the raw sample of the first runs at each checkpoint, ascending step.
    pub samples: Vec<LoggedSample>,
    /// Kept runs in run order.
    pub runs: Vec<LoggedRun>,
    /// The design filters' records, by filter name.
    pub filters: BTreeMap<String, LoggedFilter>,
    /// In file order.
    pub acceptance: Vec<AcceptanceRecord>,
    /// Attachments in file order: `scenario.toml` and the files it references.
    pub attachments: Vec<AttachmentData>,
    /// Every metadata record, by name (including the three truthsim ones).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Topics sorted by name.
    pub topics: Vec<TopicInfo>,
    /// First and last message log_time in nanoseconds (`None` without messages).
    pub time_range_ns: Option<(u64, u64)>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MomentsMsg {
    t: f64,
    step: u64,
    runs: u64,
    mean: Vec<f64>,
    std: Vec<f64>,
    cov: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RunStateMsg {
    t: f64,
    step: u64,
    run: u64,
    x: Vec<f64>,
    y: Option<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JointMsg {
    t: f64,
    step: u64,
    runs: u64,
    steps: Vec<u64>,
    mean: Vec<f64>,
    cov: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SamplesMsg {
    t: f64,
    step: u64,
    first_run: u64,
    runs: u64,
    x: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AcceptanceMsg {
    test: String,
    state: i64,
    step: u64,
    statistic: f64,
    dof: f64,
    p_value: f64,
    p_adjusted: f64,
    passed: bool,
}

impl From<AcceptanceMsg> for AcceptanceRecord {
    fn from(v: AcceptanceMsg) -> Self {
        AcceptanceRecord {
            test: v.test,
            state: v.state,
            step: v.step,
            statistic: v.statistic,
            dof: v.dof,
            p_value: v.p_value,
            p_adjusted: v.p_adjusted,
            passed: v.passed,
        }
    }
}

/// Parses one message body; `seq` names the message in the error.
fn json<T: serde::de::DeserializeOwned>(
    topic: &str,
    seq: u32,
    data: &[u8],
) -> Result<T, InputError> {
    serde_json::from_slice(data).map_err(|e| {
        InputError::at(
            format!("{topic} message {seq}"),
            format!("is not valid for its schema: {e}"),
        )
    })
}

/// Where in the log a message is (`topic step k`); builds the error key only on failure.
#[derive(Clone, Copy)]
struct At<'a> {
    topic: &'a str,
    step: u64,
}

impl At<'_> {
    fn err(self, reason: impl Into<String>) -> InputError {
        InputError::at(format!("{} step {}", self.topic, self.step), reason)
    }

    fn len(self, field: &str, got: usize, want: usize) -> Result<(), InputError> {
        if got == want {
            Ok(())
        } else {
            Err(self.err(format!("{field} has {got} entries, expected {want}")))
        }
    }
}

/// Collects the messages of a topic, then checks and orders them.
#[derive(Default)]
struct Collected {
    filters: BTreeMap<String, LoggedFilter>,
    analytic: Vec<Moments>,
    ensemble: Vec<Moments>,
    measurements: Vec<Moments>,
    checkpoints: Vec<Moments>,
    joint: Vec<StackedMoments>,
    sample_blocks: BTreeMap<u64, Vec<SamplesMsg>>,
    runs: BTreeMap<u64, Vec<RunState>>,
    acceptance: Vec<AcceptanceRecord>,
    /// topic → (schema name, message count).
    counts: BTreeMap<String, (String, u64)>,
    time_range: Option<(u64, u64)>,
}

impl Collected {
    /// Checks and stores one message of a design filter's topic.
    fn add_filter(
        &mut self,
        cfg: &RunConfig,
        topic: &str,
        h: &MessageHeader,
        data: &[u8],
    ) -> Result<(), InputError> {
        let (name, what) = schema::parse_filter_topic(topic).expect("a filter topic");
        let f = self.filters.entry(name.to_string()).or_default();
        match what {
            "checkpoints/joint" => {
                let v: JointMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                let d = v.mean.len();
                at.len("cov", v.cov.len(), d * d)?;
                f.joint = Some(StackedMoments {
                    steps: v.steps.iter().map(|&k| k as usize).collect(),
                    runs: v.runs,
                    mean: v.mean,
                    cov: v.cov,
                });
            }
            "checkpoints/samples" => {
                let v: SamplesMsg = json(topic, h.sequence, data)?;
                epoch(cfg, topic, v.step, Some(v.t), h)?;
                f.samples.push((v.step, v.runs, v.x));
            }
            "error/moments"
            | "analytic/moments"
            | "reported/moments"
            | "checkpoints/moments"
            | "checkpoints/innovations" => {
                let v: MomentsMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                let d = v.mean.len();
                let analytic = what == "analytic/moments" || what == "reported/moments";
                let m = moments(at, d, analytic, v)?;
                match what {
                    "error/moments" => f.error.push(m),
                    "analytic/moments" => f.analytic.push(m),
                    "reported/moments" => f.reported.push(m),
                    "checkpoints/innovations" => f.innovations.push(m),
                    _ => f.checkpoints.push(m),
                }
            }
            "nees" | "nis" => {
                let v: FilterStatistic = json(topic, h.sequence, data)?;
                epoch(cfg, topic, v.step, Some(v.t), h)?;
                if what == "nees" {
                    f.nees.push(v);
                } else {
                    f.nis.push(v);
                }
            }
            "consistency" => {
                let v: AcceptanceMsg = json(topic, h.sequence, data)?;
                epoch(cfg, topic, v.step, None, h)?;
                f.consistency.push(v.into());
            }
            // The error stack, the error sample and the kept runs' errors: listed, not read.
            _ => {}
        }
        Ok(())
    }

    /// Checks and stores one message of `channel`.
    fn add(
        &mut self,
        cfg: &RunConfig,
        channel: &mcap::Channel,
        h: &MessageHeader,
        data: &[u8],
    ) -> Result<(), InputError> {
        let (n, m) = (cfg.n(), cfg.m());
        let topic = channel.topic.as_str();
        let schema_name = channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("");
        match self.counts.get_mut(topic) {
            Some(entry) => entry.1 += 1,
            None => {
                self.counts
                    .insert(topic.to_string(), (schema_name.to_string(), 1));
            }
        }
        self.time_range = Some(match self.time_range {
            None => (h.log_time, h.log_time),
            Some((a, b)) => (a.min(h.log_time), b.max(h.log_time)),
        });

        // A topic this version does not know: counted and listed, otherwise ignored.
        let Some(want_schema) = schema::schema_of(topic) else {
            return Ok(());
        };
        if channel.message_encoding != MESSAGE_ENCODING || schema_name != want_schema {
            return Err(InputError::at(
                topic,
                format!(
                    "has message encoding `{}` and schema `{schema_name}`, expected `{MESSAGE_ENCODING}` and `{want_schema}`",
                    channel.message_encoding
                ),
            ));
        }
        match topic {
            schema::TOPIC_ANALYTIC
            | schema::TOPIC_ENSEMBLE
            | schema::TOPIC_CHECKPOINT_MOMENTS
            | schema::TOPIC_MEASUREMENTS => {
                let v: MomentsMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                let (dim, list) = match topic {
                    schema::TOPIC_ANALYTIC => (n, &mut self.analytic),
                    schema::TOPIC_ENSEMBLE => (n, &mut self.ensemble),
                    schema::TOPIC_CHECKPOINT_MOMENTS => (n, &mut self.checkpoints),
                    _ => (m, &mut self.measurements),
                };
                list.push(moments(at, dim, topic == schema::TOPIC_ANALYTIC, v)?);
            }
            schema::TOPIC_CHECKPOINT_JOINT => {
                let v: JointMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                if v.steps.iter().max() != Some(&v.step) {
                    return Err(at.err(format!("step is not the last of steps {:?}", v.steps)));
                }
                let d = v.steps.len() * n;
                at.len("mean", v.mean.len(), d)?;
                at.len("cov", v.cov.len(), d * d)?;
                self.joint.push(StackedMoments {
                    steps: v.steps.iter().map(|&k| k as usize).collect(),
                    runs: v.runs,
                    mean: v.mean,
                    cov: v.cov,
                });
            }
            schema::TOPIC_CHECKPOINT_SAMPLES => {
                let v: SamplesMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                at.len("x", v.x.len(), (v.runs as usize).saturating_mul(n))?;
                self.sample_blocks.entry(v.step).or_default().push(v);
            }
            schema::TOPIC_ACCEPTANCE => {
                let v: AcceptanceMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, None, h)?;
                let limit = cfg.index_bound(&v.test);
                if !(-1..limit as i64).contains(&v.state) {
                    return Err(at.err(format!(
                        "test `{}` has state {}, not −1 or an index < {limit}",
                        v.test, v.state
                    )));
                }
                self.acceptance.push(v.into());
            }
            _ if schema::parse_filter_topic(topic).is_some() => {
                self.add_filter(cfg, topic, h, data)?;
            }
            _ => {
                let run = schema::parse_run_topic(topic).expect("schema_of matched a run topic");
                let v: RunStateMsg = json(topic, h.sequence, data)?;
                let at = epoch(cfg, topic, v.step, Some(v.t), h)?;
                if v.run != run {
                    return Err(at.err(format!("says run {}", v.run)));
                }
                at.len("x", v.x.len(), n)?;
                if let Some(y) = &v.y {
                    at.len("y", y.len(), m)?;
                }
                self.runs.entry(run).or_default().push(RunState {
                    step: v.step,
                    t: v.t,
                    x: v.x,
                    y: v.y,
                });
            }
        }
        Ok(())
    }
}

/// The checks every message shares: step in range, log_time = publish_time = step · dt_ns,
/// t = step · dt_s (`None` for messages without `t`). Returns where the message is.
fn epoch<'t>(
    cfg: &RunConfig,
    topic: &'t str,
    step: u64,
    t: Option<f64>,
    h: &MessageHeader,
) -> Result<At<'t>, InputError> {
    let at = At { topic, step };
    if step > cfg.steps {
        return Err(at.err(format!("is beyond the last step {}", cfg.steps)));
    }
    let want = step * cfg.dt_ns;
    if h.log_time != want || h.publish_time != want {
        return Err(at.err(format!(
            "log_time {} / publish_time {} ns, expected step * dt_ns = {want}",
            h.log_time, h.publish_time
        )));
    }
    if let Some(t) = t.filter(|&t| t != cfg.time(step)) {
        return Err(at.err(format!(
            "t = {t} s, expected step * dt_s = {}",
            f64_text(cfg.time(step))
        )));
    }
    Ok(at)
}

/// Checks a moments message of dimension `dim` (`runs` is 0 exactly for analytic moments).
fn moments(at: At, dim: usize, analytic: bool, m: MomentsMsg) -> Result<Moments, InputError> {
    at.len("mean", m.mean.len(), dim)?;
    at.len("std", m.std.len(), dim)?;
    at.len("cov", m.cov.len(), dim * dim)?;
    if analytic != (m.runs == 0) {
        return Err(at.err(format!(
            "runs = {} (0 exactly for analytic moments)",
            m.runs
        )));
    }
    let moments = Moments {
        step: m.step as usize,
        runs: m.runs,
        mean: m.mean,
        cov: m.cov,
    };
    // The writer derives std from cov; a std that disagrees is a damaged or foreign log.
    if let Some(i) =
        (0..dim).find(|&i| m.std[i].to_bits() != moments.cov[i * dim + i].sqrt().to_bits())
    {
        return Err(at.err(format!(
            "std[{i}] = {} is not the square root of cov[{i}][{i}] = {}",
            f64_text(m.std[i]),
            f64_text(moments.cov[i * dim + i])
        )));
    }
    Ok(moments)
}

/// Largest record or decompressed chunk the reader accepts: a corrupt length field must give an
/// error, not an allocation of exabytes. truthsim's chunks are about 1 MiB uncompressed.
fn record_limit(file_len: usize) -> usize {
    file_len.saturating_mul(32).clamp(64 << 20, 1 << 30)
}

/// Calls `each` for every message in the data section, in file order, with its channel from the
/// summary. The chunk, data-section and summary-section CRCs are checked on the way to the end
/// magic.
///
/// mcap's `MessageStream` would do, but it sets no record-length limit, so one flipped bit in a
/// chunk header makes it try to allocate the corrupt length and abort the process; the
/// sans-io reader takes the limit.
fn read_messages(
    bytes: &[u8],
    summary: &mcap::Summary,
    mut each: impl FnMut(&mcap::Channel, &MessageHeader, &[u8]) -> Result<(), InputError>,
) -> Result<(), InputError> {
    let damaged = |e: mcap::McapError| InputError::at("", format!("has a damaged record: {e}"));
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(record_limit(bytes.len()))
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_emit_chunks(false),
    );
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        match event.map_err(damaged)? {
            LinearReadEvent::ReadRequest(need) => {
                let len = need.min(rest.len());
                reader.insert(len).copy_from_slice(&rest[..len]);
                reader.notify_read(len);
                rest = &rest[len..];
            }
            LinearReadEvent::Record {
                opcode: op::MESSAGE,
                data,
            } => {
                let Record::Message { header, data } =
                    mcap::parse_record(op::MESSAGE, data).map_err(damaged)?
                else {
                    unreachable!("a message opcode parses as a message");
                };
                let channel = summary.channels.get(&header.channel_id).ok_or_else(|| {
                    InputError::at(
                        "",
                        format!(
                            "has a message on channel {} that the summary does not list",
                            header.channel_id
                        ),
                    )
                })?;
                each(channel, &header, &data)?;
            }
            LinearReadEvent::Record { .. } => {}
        }
    }
    Ok(())
}

/// Sorts by step and refuses two messages at one step.
fn by_step<T>(topic: &str, mut v: Vec<T>, step: impl Fn(&T) -> u64) -> Result<Vec<T>, InputError> {
    v.sort_by_key(&step);
    if let Some(w) = v.windows(2).find(|w| step(&w[0]) == step(&w[1])) {
        let at = At {
            topic,
            step: step(&w[0]),
        };
        return Err(at.err("appears twice"));
    }
    Ok(v)
}

/// `shard I of K, blocks a…b (runs …)` from the run config's `shard` value (as written, when it
/// does not parse).
fn shard_line(text: &str) -> String {
    #[derive(Deserialize)]
    struct Shard {
        index: u64,
        count: u64,
        blocks: [u64; 2],
    }
    match serde_json::from_str::<Shard>(text) {
        Ok(sh) => format!(
            "{} of {} (0-based), reduction blocks {}…{} = runs {}…",
            sh.index,
            sh.count,
            sh.blocks[0],
            sh.blocks[1],
            sh.blocks[0] * 256
        ),
        Err(_) => text.to_string(),
    }
}

/// The `merged from` lines of `inspect`: one per shard (file, index, blocks).
fn merged_lines(text: &str) -> String {
    #[derive(Deserialize)]
    struct From {
        file: String,
        index: u64,
        blocks: [u64; 2],
    }
    let mut out = String::new();
    match serde_json::from_str::<Vec<From>>(text) {
        Ok(list) => {
            let _ = writeln!(out, "  merged from   {} shard log(s):", list.len());
            for f in &list {
                let _ = writeln!(
                    out,
                    "    shard {:>4}  blocks {}…{}  {}",
                    f.index, f.blocks[0], f.blocks[1], f.file
                );
            }
        }
        Err(_) => {
            let _ = writeln!(out, "  merged from   {text}");
        }
    }
    out
}

/// The metadata and attachments of a truthsim log, without its messages.
#[derive(Debug, Clone)]
pub struct LogHeader {
    /// The effective run configuration (`truthsim.run_config`).
    pub config: RunConfig,
    /// How the run ended (`truthsim.run_status`).
    pub status: Status,
    /// Runs in the statistics.
    pub runs_completed: u64,
    /// The last step an interrupted run covers, when fewer than the config's.
    pub steps_completed: Option<u64>,
    /// `truthsim.acceptance`, when the tests ran.
    pub acceptance_summary: Option<AcceptanceSummary>,
    /// Attachments in file order.
    pub attachments: Vec<AttachmentData>,
    /// Every metadata record, by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl LogHeader {
    /// Reads and checks the header of a truthsim log held in memory (errors without the file
    /// name: the caller adds it).
    pub(crate) fn parse(bytes: &[u8]) -> Result<(mcap::Summary, LogHeader), InputError> {
        let whole = |reason: String| InputError::at("", reason);
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(whole(
                "is not an MCAP file (it does not start with the MCAP magic bytes)".into(),
            ));
        }
        if bytes.len() < 2 * mcap::MAGIC.len() || !bytes.ends_with(mcap::MAGIC) {
            return Err(whole(format!(
                "is truncated or was never finished: an MCAP file without its end magic ({} bytes); \
                 a killed run leaves such a file, a finished or interrupted truthsim log never does",
                bytes.len()
            )));
        }
        let summary = match mcap::Summary::read(bytes) {
            Ok(Some(s)) => s,
            Ok(None) => {
                return Err(whole(
                    "has no MCAP summary section (not written by truthsim)".into(),
                ));
            }
            Err(e) => return Err(whole(format!("has a damaged MCAP summary section: {e}"))),
        };

        let mut metadata = BTreeMap::new();
        for index in &summary.metadata_indexes {
            let record = mcap::read::metadata(bytes, index).map_err(|e| {
                whole(format!(
                    "has a damaged metadata record `{}`: {e}",
                    index.name
                ))
            })?;
            if metadata
                .insert(record.name.clone(), record.metadata)
                .is_some()
            {
                return Err(InputError::at(
                    format!("metadata.{}", record.name),
                    "appears twice",
                ));
            }
        }
        let Some(run_config) = metadata.get(metadata::RUN_CONFIG) else {
            return Err(whole(format!(
                "is an MCAP file but not a truthsim log (no `{}` metadata)",
                metadata::RUN_CONFIG
            )));
        };
        let config = RunConfig::from_metadata(run_config)?;
        let Some(status) = metadata.get(metadata::RUN_STATUS) else {
            return Err(whole(format!(
                "has no `{}` metadata: the run that wrote it did not finish the log",
                metadata::RUN_STATUS
            )));
        };
        let (status, runs_completed, steps_completed) = Status::from_metadata(status)?;
        let acceptance_summary = metadata
            .get(metadata::ACCEPTANCE)
            .map(AcceptanceSummary::from_metadata)
            .transpose()?;

        let mut attachments = Vec::new();
        for index in &summary.attachment_indexes {
            let a = mcap::read::attachment(bytes, index)
                .map_err(|e| whole(format!("has a damaged attachment `{}`: {e}", index.name)))?;
            attachments.push(AttachmentData {
                name: a.name,
                media_type: a.media_type,
                data: a.data.into_owned(),
            });
        }
        Ok((
            summary,
            LogHeader {
                config,
                status,
                runs_completed,
                steps_completed,
                acceptance_summary,
                attachments,
                metadata,
            },
        ))
    }

    /// Reads the header of the log in `bytes`; `name` is used in error messages.
    ///
    /// # Errors
    /// As [`RunLog::from_bytes`], for the metadata and attachments.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<LogHeader, InputError> {
        Self::parse(bytes)
            .map(|(_, h)| h)
            .map_err(|e| e.in_file(name))
    }
}

/// The CRCs of `bytes` that are zero — MCAP's "not computed", which the reader cannot check:
/// the summary's (footer), the data section's (data end record) and each chunk's. A truthsim
/// log has all of them.
pub(crate) fn missing_crcs(bytes: &[u8], summary: &mcap::Summary) -> Vec<String> {
    let word = |at: usize| -> Option<u32> {
        bytes
            .get(at..at + 4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
    };
    let mut missing = Vec::new();
    // Footer: opcode, length, summary_start, summary_offset_start, summary_crc; then the magic.
    let end = bytes.len().saturating_sub(mcap::MAGIC.len());
    if word(end.saturating_sub(4)) == Some(0) {
        missing.push("the summary section's CRC".to_string());
    }
    let summary_start = bytes
        .get(end.saturating_sub(20)..end.saturating_sub(12))
        .map_or(0, |b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        as usize;
    // Data end: opcode 0x0F, length 4, data_section_crc, just before the summary.
    if summary_start >= 13
        && bytes.get(summary_start - 13) == Some(&0x0F)
        && word(summary_start - 4) == Some(0)
    {
        missing.push("the data section's CRC".to_string());
    }
    // Chunk: opcode, length, start time, end time, uncompressed size, uncompressed CRC, ….
    let chunks = summary
        .chunk_indexes
        .iter()
        .filter(|c| word(c.chunk_start_offset as usize + 33) == Some(0))
        .count();
    if chunks > 0 {
        missing.push(format!(
            "{chunks} of {} chunks' CRCs",
            summary.chunk_indexes.len()
        ));
    }
    missing
}

/// Calls `each(channel, header, payload)` for every message of the log in `bytes`, in file
/// order, checking chunk and section CRCs (errors without the file name).
pub(crate) fn for_each_message(
    bytes: &[u8],
    summary: &mcap::Summary,
    each: impl FnMut(&mcap::Channel, &MessageHeader, &[u8]) -> Result<(), InputError>,
) -> Result<(), InputError> {
    read_messages(bytes, summary, each)
}

impl RunLog {
    /// Reads and checks a truthsim log.
    pub fn open(path: impl AsRef<Path>) -> Result<RunLog, InputError> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let bytes = crate::files::read_regular(path, crate::files::MAX_LOG_BYTES)
            .map_err(|e| InputError::at("", format!("the log {e}")).in_file(&shown))?;
        Self::from_bytes(&bytes, &shown)
    }

    /// Reads and checks a truthsim log held in memory; `name` is used in error messages.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<RunLog, InputError> {
        Self::parse(bytes, name).map_err(|e| e.in_file(name))
    }

    fn parse(bytes: &[u8], name: &str) -> Result<RunLog, InputError> {
        let (summary, h) = LogHeader::parse(bytes)?;
        let LogHeader {
            config,
            status,
            runs_completed,
            steps_completed,
            acceptance_summary,
            attachments,
            metadata,
        } = h;

        let mut got = Collected::default();
        read_messages(bytes, &summary, |channel, header, data| {
            got.add(&config, channel, header, data)
        })?;
        let counts = got.counts;
        let time_range = got.time_range;

        let mut samples = Vec::new();
        for (step, mut blocks) in got.sample_blocks {
            let topic = schema::TOPIC_CHECKPOINT_SAMPLES;
            blocks.sort_by_key(|b| b.first_run);
            let mut x = Vec::new();
            let mut next_run = 0;
            for b in blocks {
                if b.first_run != next_run {
                    return Err(At { topic, step }.err(format!(
                        "block starts at run {} where run {next_run} was expected",
                        b.first_run
                    )));
                }
                next_run += b.runs;
                x.extend_from_slice(&b.x);
            }
            if next_run > config.sample_runs {
                return Err(At { topic, step }.err(format!(
                    "holds {next_run} runs, more than sample_runs = {}",
                    config.sample_runs
                )));
            }
            samples.push(LoggedSample {
                step,
                t: config.time(step),
                runs: next_run,
                x,
            });
        }
        let runs = got
            .runs
            .into_iter()
            .map(|(run, states)| {
                let states = by_step(&schema::run_topic(run), states, |s| s.step)?;
                Ok(LoggedRun { run, states })
            })
            .collect::<Result<Vec<_>, InputError>>()?;

        let missing_crcs = missing_crcs(bytes, &summary);
        Ok(RunLog {
            path: name.to_string(),
            missing_crcs,
            status,
            runs_completed,
            steps_completed,
            acceptance_summary,
            analytic: by_step(schema::TOPIC_ANALYTIC, got.analytic, |x| x.step as u64)?,
            ensemble: by_step(schema::TOPIC_ENSEMBLE, got.ensemble, |x| x.step as u64)?,
            measurements: by_step(schema::TOPIC_MEASUREMENTS, got.measurements, |x| {
                x.step as u64
            })?,
            checkpoints: by_step(schema::TOPIC_CHECKPOINT_MOMENTS, got.checkpoints, |x| {
                x.step as u64
            })?,
            joint: got.joint,
            samples,
            runs,
            filters: got.filters,
            acceptance: got.acceptance,
            attachments,
            metadata,
            topics: counts
                .into_iter()
                .map(|(topic, (schema, messages))| TopicInfo {
                    topic,
                    schema,
                    messages,
                })
                .collect(),
            time_range_ns: time_range,
            config,
        })
    }

    /// The bytes of the attachment `name`.
    pub fn attachment(&self, name: &str) -> Option<&[u8]> {
        self.attachments
            .iter()
            .find(|a| a.name == name)
            .map(|a| a.data.as_slice())
    }

    /// The attached scenario text (`scenario.toml`), if present and UTF-8.
    pub fn scenario_text(&self) -> Option<&str> {
        self.attachment("scenario.toml")
            .and_then(|b| std::str::from_utf8(b).ok())
    }

    /// What `truthsim inspect` prints: run config, status, topics with message counts and schema
    /// names, time range, attachments, verdict and rejected tests.
    pub fn summary(&self) -> String {
        let c = &self.config;
        let mut s = String::new();
        let _ = writeln!(s, "truthsim log {}", self.path);
        let _ = writeln!(
            s,
            "  format        {} (written by truthsim {})",
            metadata::FORMAT,
            c.version
        );
        let _ = writeln!(
            s,
            "  status        {} ({} of {} runs completed)",
            self.status.as_str(),
            self.runs_completed,
            c.runs
        );
        if let Some(shard) = c.extra.get("shard") {
            let _ = writeln!(s, "  shard         {}", shard_line(shard));
        }
        if let Some(from) = c.extra.get("merged_from") {
            let _ = write!(s, "{}", merged_lines(from));
        }
        if let Some(missing) = c.extra.get("shards_missing") {
            let _ = writeln!(s, "  missing       blocks {missing} (a partial merge)");
        }
        let _ = writeln!(s, "  scenario      {}", c.scenario);
        let _ = writeln!(s, "  seed          {}", c.seed);
        let _ = writeln!(
            s,
            "  time grid     dt = {} s ({} ns), {} steps, duration {} s",
            f64_text(c.dt_s),
            c.dt_ns,
            c.steps,
            f64_text(c.duration_s())
        );
        let states: Vec<String> = c
            .states
            .iter()
            .zip(&c.units)
            .map(|(n, u)| {
                if u.is_empty() {
                    n.clone()
                } else {
                    format!("{n} [{u}]")
                }
            })
            .collect();
        let _ = writeln!(s, "  states        {}", states.join(", "));
        if c.m() > 0 {
            let _ = writeln!(
                s,
                "  measurements  {} every {} steps",
                c.measurements.join(", "),
                c.measurement_every
            );
        } else {
            let _ = writeln!(s, "  measurements  none");
        }
        let _ = writeln!(s, "  qd method     {}", c.qd_method);
        let _ = writeln!(s, "  rng           {}", c.rng);
        let _ = writeln!(s, "  record every  {} steps", c.record_every);
        let _ = writeln!(s, "  checkpoints   {:?}", c.checkpoints);
        let _ = writeln!(s, "  joint sets    {:?}", c.joint_checkpoints);
        let _ = writeln!(
            s,
            "  kept runs     {}   raw sample: first {} runs",
            c.keep_runs, c.sample_runs
        );
        for (k, v) in &c.extra {
            let _ = writeln!(s, "  {k:<13} {v}");
        }
        if self.missing_crcs.is_empty() {
            let _ = writeln!(s, "  integrity     every CRC present and verified");
        } else {
            let _ = writeln!(
                s,
                "  integrity     WARNING: no CRC for {} — a truthsim log has them all: this \
                 file was changed after it was written and its contents cannot be verified",
                self.missing_crcs.join(", ")
            );
        }
        match &self.acceptance_summary {
            Some(a) => {
                let _ = writeln!(
                    s,
                    "  acceptance    {} (as stored in the log; `truthsim check` re-runs the \
                     tests): {} of {} tests rejected at family-wise alpha = {}",
                    a.verdict,
                    a.rejected,
                    a.tests,
                    f64_text(a.alpha)
                );
                for (k, v) in &a.extra {
                    let _ = writeln!(s, "    {k}: {v}");
                }
                let rejected: Vec<&AcceptanceRecord> =
                    self.acceptance.iter().filter(|r| !r.passed).collect();
                const SHOWN: usize = 20;
                for r in rejected.iter().take(SHOWN) {
                    let state = self.test_label(&r.test, r.state);
                    let _ = writeln!(
                        s,
                        "    rejected: {} on {state} at step {} (t = {} s): statistic {:.4}, dof {}, p = {:.3e}, Holm p = {:.3e}",
                        r.test,
                        r.step,
                        f64_text(c.time(r.step)),
                        r.statistic,
                        r.dof,
                        r.p_value,
                        r.p_adjusted
                    );
                }
                if rejected.len() > SHOWN {
                    let _ = writeln!(s, "    ... and {} more rejected", rejected.len() - SHOWN);
                }
            }
            None => {
                let _ = writeln!(s, "  acceptance    not run");
            }
        }
        // The design filters and their consistency verdicts (`truthsim.filters`).
        if let Some(list) = self
            .metadata
            .get(super::metadata::FILTERS)
            .and_then(|m| m.get("filters"))
            .and_then(|t| serde_json::from_str::<Vec<serde_json::Value>>(t).ok())
        {
            for f in list {
                let ratios: Vec<String> = f["max_sigma_ratio"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .map(|v| match v.as_f64() {
                                Some(x) => format!("{x:.3}"),
                                None => v.as_str().unwrap_or("?").to_string(),
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                let _ = writeln!(
                    s,
                    "  filter        {} ({} states): {} (as stored); largest actual σ / reported σ: [{}]",
                    f["name"].as_str().unwrap_or("?"),
                    f["states"].as_array().map_or(0, Vec::len),
                    f["verdict"].as_str().unwrap_or("?"),
                    ratios.join(", ")
                );
            }
        }
        match self.time_range_ns {
            Some((a, b)) => {
                let _ = writeln!(
                    s,
                    "messages: log_time {} s .. {} s",
                    f64_text(a as f64 * 1e-9),
                    f64_text(b as f64 * 1e-9)
                );
            }
            None => {
                let _ = writeln!(s, "messages: none");
            }
        }
        let width = self.topics.iter().map(|t| t.topic.len()).max().unwrap_or(0);
        let swidth = self
            .topics
            .iter()
            .map(|t| t.schema.len())
            .max()
            .unwrap_or(0);
        for t in &self.topics {
            let _ = writeln!(
                s,
                "  {:<width$}  {:<swidth$}  {:>8} messages",
                t.topic, t.schema, t.messages
            );
        }
        let _ = writeln!(s, "attachments:");
        if self.attachments.is_empty() {
            let _ = writeln!(s, "  none");
        }
        for a in &self.attachments {
            let _ = writeln!(s, "  {}  {}  {} bytes", a.name, a.media_type, a.data.len());
        }
        s
    }

    /// `dv` for a state index, `joint` for −1.
    pub fn state_label(&self, state: i64) -> String {
        usize::try_from(state)
            .ok()
            .and_then(|i| self.config.states.get(i))
            .cloned()
            .unwrap_or_else(|| "joint".to_string())
    }

    /// The label of a test record: the measurement name for a `y_` test, `w <state>` or
    /// `innovation w` for a one-step innovation test (its step k is that of k → k + 1), else
    /// [`state_label`](Self::state_label).
    pub fn test_label(&self, test: &str, state: i64) -> String {
        if test.starts_with(crate::acceptance::MEASUREMENT_PREFIX) {
            return usize::try_from(state)
                .ok()
                .and_then(|i| self.config.measurements.get(i))
                .map_or_else(|| "measurements".to_string(), |y| format!("y {y}"));
        }
        if test.starts_with(crate::acceptance::INNOVATION_PREFIX) {
            return usize::try_from(state)
                .ok()
                .and_then(|i| self.config.states.get(i))
                .map_or_else(|| "innovation w".to_string(), |x| format!("w {x}"));
        }
        self.state_label(state)
    }
}
