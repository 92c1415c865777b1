//! `truthsim merge`: shard logs → the ensemble's log, identical to the single-machine run's.
//!
//! Owns the checks that a set of files is the shards of one ensemble (the same scenario text,
//! seed, version, run count, K and every other run setting; no duplicate, no gap, none
//! interrupted — or, with `--allow-partial`, what is there), and the merge itself, which flows
//! one way:
//!
//! ```text
//! headers   every shard's metadata, checked against the first; sorted by index
//! scenario  the run's scenario rebuilt from the attached text and the run config
//! analytic  the analytic side, recomputed (the same code as the run's)
//! fold      shard by shard, in index order: its block records → engine::fold, in block order;
//!           its kept runs' messages copied as they are
//! verdict   the folded ensemble → Evidence → the acceptance tests → the log's last records
//! ```
//!
//! One shard's bytes are in memory at a time and the fold keeps one accumulator per recorded
//! epoch, so memory does not grow with K.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use super::plan::{ShardPlan, shard_blocks};
use super::record::{self, TOPIC_SHARD_BLOCKS, TOPIC_SHARD_SEGMENTS};
use crate::acceptance::{AcceptanceConfig, AcceptanceReport, try_evaluate_with};
use crate::engine::{
    EnsembleResult, EpochAccumulators, Execution, Flow, Observer, SimdPath, TotalsFold,
};
use crate::error::{Error, InputError};
use crate::log::reader::{LogHeader, for_each_message};
use crate::log::schema;
use crate::log::{LogWriter, RunConfig, Status};
use crate::moments::Moments;
use crate::pipeline::{Design, Evidence, Overrides, Prepared, write_acceptance, write_checkpoints};
use crate::scenario::Scenario;

/// How to merge.
#[derive(Debug, Clone, Default)]
pub struct MergeOptions {
    /// Merge the shards that are there (missing or interrupted ones left out) into a log marked
    /// `partial`, instead of refusing.
    pub allow_partial: bool,
}

/// What a merge produced.
#[derive(Debug)]
pub struct MergeOutcome {
    /// The merged log's path.
    pub out: PathBuf,
    /// Runs in the merged ensemble.
    pub runs: u64,
    /// Runs of the whole ensemble.
    pub runs_requested: u64,
    /// K.
    pub shards: usize,
    /// The shards merged.
    pub merged: usize,
    /// Block ranges left out (a partial merge).
    pub missing: Vec<Range<usize>>,
    /// The scenario's name.
    pub scenario: String,
    /// The verdict on the merged ensemble.
    pub report: AcceptanceReport,
}

/// One shard log's header, checked.
struct ShardFile {
    path: PathBuf,
    shown: String,
    header: LogHeader,
    plan: ShardPlan,
}

fn refuse(file: &str, key: &str, reason: impl Into<String>) -> Error {
    InputError::at(key, reason).in_file(file).into()
}

fn read_bytes(path: &Path, shown: &str) -> Result<Vec<u8>, Error> {
    crate::files::read_regular(path, crate::files::MAX_LOG_BYTES)
        .map_err(|e| refuse(shown, "", format!("the shard log {e}")))
}

/// The header of the shard log at `path`.
fn shard_file(path: &Path) -> Result<ShardFile, Error> {
    let shown = path.display().to_string();
    let bytes = read_bytes(path, &shown)?;
    let header = LogHeader::from_bytes(&bytes, &shown)?;
    let Some(text) = header.config.extra.get("shard") else {
        return Err(refuse(
            &shown,
            "truthsim.run_config.shard",
            "is missing: this is not a shard log (merge takes the logs of `truthsim run \
             --shard I/K`)",
        ));
    };
    let plan =
        ShardPlan::from_json(text).map_err(|r| refuse(&shown, "truthsim.run_config.shard", r))?;
    Ok(ShardFile {
        path: path.to_path_buf(),
        shown,
        header,
        plan,
    })
}

/// The run-config keys (and attachments) every shard of one ensemble has in common: all of
/// them but the shard's own.
fn common_config(c: &RunConfig) -> BTreeMap<String, String> {
    let mut m = c.to_metadata();
    m.remove("shard");
    m
}

/// Checks `f` against the reference shard `r`; names the first difference.
fn check_same_ensemble(r: &ShardFile, f: &ShardFile) -> Result<(), Error> {
    let (a, b) = (&r.header.config, &f.header.config);
    let first = [
        ("version", a.version == b.version, &a.version, &b.version),
        (
            "scenario",
            a.scenario == b.scenario,
            &a.scenario,
            &b.scenario,
        ),
    ];
    for (key, same, x, y) in first {
        if !same {
            return Err(refuse(
                &f.shown,
                &format!("truthsim.run_config.{key}"),
                format!(
                    "is `{y}`, but `{x}` in {}: not a shard of the same ensemble",
                    r.shown
                ),
            ));
        }
    }
    let (ca, cb) = (common_config(a), common_config(b));
    // seed, runs and K first: the usual mistakes, named as such.
    for key in ["seed", "runs"] {
        if ca.get(key) != cb.get(key) {
            return Err(refuse(
                &f.shown,
                &format!("truthsim.run_config.{key}"),
                format!(
                    "is {}, but {} in {}: not a shard of the same ensemble",
                    cb.get(key).map_or("missing", String::as_str),
                    ca.get(key).map_or("missing", String::as_str),
                    r.shown
                ),
            ));
        }
    }
    if r.plan.count != f.plan.count {
        return Err(refuse(
            &f.shown,
            "truthsim.run_config.shard.count",
            format!(
                "is shard {} of {}, but {} is of {} shards: shards of one merge share K",
                f.plan.index, f.plan.count, r.shown, r.plan.count
            ),
        ));
    }
    let texts = |h: &LogHeader| -> Vec<(String, Vec<u8>)> {
        h.attachments
            .iter()
            .map(|a| (a.name.clone(), a.data.clone()))
            .collect()
    };
    if texts(&r.header) != texts(&f.header) {
        return Err(refuse(
            &f.shown,
            "attachments",
            format!(
                "its scenario text (or a file it references) differs from {}'s: not a shard \
                 of the same ensemble",
                r.shown
            ),
        ));
    }
    for (key, va) in &ca {
        if cb.get(key) != Some(va) {
            return Err(refuse(
                &f.shown,
                &format!("truthsim.run_config.{key}"),
                format!(
                    "is {}, but {va} in {}: not a shard of the same ensemble",
                    cb.get(key).map_or("missing", String::as_str),
                    r.shown
                ),
            ));
        }
    }
    if let Some(key) = cb.keys().find(|k| !ca.contains_key(*k)) {
        return Err(refuse(
            &f.shown,
            &format!("truthsim.run_config.{key}"),
            format!("is not in {}: not a shard of the same ensemble", r.shown),
        ));
    }
    Ok(())
}

/// The scenario of the run the shards are part of: the attached text with the run config's
/// runs, seed, duration, kept runs and α — what `truthsim run` applied.
fn run_scenario(r: &ShardFile) -> Result<Scenario, Error> {
    let h = &r.header;
    let base = crate::pipeline::attached_scenario(&h.attachments, &r.shown, "")?;
    let c = &h.config;
    let alpha = c
        .extra
        .get("alpha")
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| refuse(&r.shown, "truthsim.run_config.alpha", "is not a number"))
        })
        .transpose()?;
    let overrides = Overrides {
        runs: Some(c.runs),
        seed: Some(c.seed),
        duration_s: (base.grid.steps() as u64 != c.steps).then_some(c.steps as f64 * c.dt_s),
        keep_runs: Some(c.keep_runs as usize),
        alpha,
    };
    overrides
        .apply(&base)
        .map_err(|e| Error::from(e.in_file(&r.shown)))
}

/// A progress hook: `on_progress(shards_done, shards)`; Stop ends the merge with
/// [`Error::Interrupted`] and no output.
fn ask(observer: &mut dyn Observer, done: usize, total: usize) -> Result<(), Error> {
    match observer.on_progress(done as u64, total as u64) {
        Flow::Stop => Err(Error::Interrupted),
        Flow::Continue => Ok(()),
    }
}

/// Merges the shard logs `paths` (any order) into `out`.
///
/// # Errors
/// [`InputError`] (exit 2) naming the file for: a file that is not a finished truthsim shard
/// log; shards of different scenario text, seed, version, runs, K or any other run setting; a
/// duplicate index; a missing shard or an interrupted one (unless
/// [`MergeOptions::allow_partial`]); a damaged shard record. I/O errors, numerical failures,
/// and [`Error::Interrupted`] when the observer stops it (nothing is written then).
pub fn merge(
    paths: &[PathBuf],
    out: &Path,
    options: &MergeOptions,
    observer: &mut dyn Observer,
) -> Result<MergeOutcome, Error> {
    if paths.is_empty() {
        return Err(InputError::at("merge", "needs at least one shard log").into());
    }
    if observer.on_start(0) == Flow::Stop {
        return Err(Error::Interrupted);
    }
    // 1. Headers: one file at a time, checked against the first.
    // The first file is the reference; the others keep only what the merge needs (their
    // attachments and metadata are dropped once checked, so memory does not grow with K).
    let mut files: Vec<ShardFile> = Vec::with_capacity(paths.len());
    let mut first: Option<ShardFile> = None;
    for p in paths {
        let mut f = shard_file(p)?;
        match &first {
            None => {
                first = Some(ShardFile {
                    path: f.path.clone(),
                    shown: f.shown.clone(),
                    header: f.header.clone(),
                    plan: f.plan.clone(),
                });
            }
            Some(r) => check_same_ensemble(r, &f)?,
        }
        f.header.attachments = Vec::new();
        f.header.metadata = BTreeMap::new();
        f.header.config.extra = BTreeMap::new();
        f.header.acceptance_summary = None;
        files.push(f);
    }
    let reference = first.expect("at least one file");
    files.sort_by_key(|f| f.plan.index);
    for w in files.windows(2) {
        if w[0].plan.index == w[1].plan.index {
            return Err(refuse(
                &w[1].shown,
                "truthsim.run_config.shard.index",
                format!(
                    "is shard {} of {}, and so is {}: a shard given twice",
                    w[1].plan.index, w[1].plan.count, w[0].shown
                ),
            ));
        }
    }
    let reference = &reference;
    let k = reference.plan.count;
    let cfg0 = reference.header.config.clone();
    let n_blocks = (cfg0.runs as usize).div_ceil(crate::engine::REDUCTION_BLOCK_RUNS);
    for f in &files {
        if f.plan.count > n_blocks || f.plan.blocks != shard_blocks(f.plan.index, k, n_blocks) {
            return Err(refuse(
                &f.shown,
                "truthsim.run_config.shard.blocks",
                format!(
                    "blocks {}…{} are not shard {} of {k} of {n_blocks} blocks",
                    f.plan.blocks.start,
                    f.plan.blocks.end.saturating_sub(1),
                    f.plan.index
                ),
            ));
        }
    }
    // Missing and interrupted shards.
    let mut missing: Vec<Range<usize>> = Vec::new();
    let mut present = files.iter().map(|f| f.plan.index).peekable();
    for i in 0..k {
        if present.peek() == Some(&i) {
            present.next();
        } else {
            missing.push(shard_blocks(i, k, n_blocks));
            if !options.allow_partial {
                return Err(InputError::at(
                    "merge",
                    format!(
                        "shard {i} of {k} (reduction blocks {}…{}) is missing among the {} \
                         shard log(s) given: run `truthsim run … --shard {i}/{k}` (a shard is \
                         deterministic) or merge with --allow-partial",
                        missing.last().expect("pushed").start,
                        missing.last().expect("pushed").end - 1,
                        files.len()
                    ),
                )
                .into());
            }
        }
    }
    let mut use_files: Vec<&ShardFile> = Vec::new();
    for f in &files {
        if f.header.status != Status::Complete {
            if !options.allow_partial {
                return Err(refuse(
                    &f.shown,
                    "truthsim.run_status.status",
                    format!(
                        "is `{}`: shard {} of {k} did not finish; rerun it (`--shard {}/{k}`, a \
                         shard is deterministic) or merge with --allow-partial",
                        f.header.status.as_str(),
                        f.plan.index,
                        f.plan.index
                    ),
                ));
            }
            missing.push(f.plan.blocks.clone());
        } else {
            use_files.push(f);
        }
    }
    missing.sort_by_key(|r| r.start);
    if use_files.is_empty() {
        return Err(InputError::at("merge", "no complete shard to merge").into());
    }

    // 2. The run's scenario, checked against the run config it must reproduce.
    let s = run_scenario(reference)?;
    let prepared = Prepared::new(s)?;
    let scenario = &prepared.scenario;
    let mut design = Design::of(scenario);
    if let Some(joint) = cfg0
        .extra
        .get("joint_test_steps")
        .and_then(|t| serde_json::from_str::<Vec<usize>>(t).ok())
    {
        design.joint = joint;
    }
    let mut rebuilt = prepared.run_config(&design.checkpoints, &design.joint);
    rebuilt.extra.insert(
        "scenario_origin".into(),
        cfg0.extra
            .get("scenario_origin")
            .cloned()
            .unwrap_or_default(),
    );
    let (want, got) = (common_config(&cfg0), common_config(&rebuilt));
    if let Some((key, v)) = want.iter().find(|(key, v)| got.get(*key) != Some(*v)) {
        return Err(refuse(
            &reference.shown,
            &format!("truthsim.run_config.{key}"),
            format!(
                "is {v}, but the attached scenario with the run's settings gives {}: the \
                 shard was written by a different truthsim or edited",
                got.get(key).map_or("nothing", String::as_str)
            ),
        ));
    }

    // 3. The merged log: the run config of the single-machine run plus the shard list.
    let mut config = cfg0.clone();
    config.extra.remove("shard");
    let merged_from: Vec<serde_json::Value> = use_files
        .iter()
        .map(|f| {
            serde_json::json!({
                "file": f.shown,
                "index": f.plan.index,
                "blocks": [f.plan.blocks.start, f.plan.blocks.end - 1],
            })
        })
        .collect();
    config.extra.insert(
        "merged_from".into(),
        serde_json::Value::Array(merged_from).to_string(),
    );
    if !missing.is_empty() {
        let m: Vec<[usize; 2]> = missing.iter().map(|r| [r.start, r.end - 1]).collect();
        config.extra.insert(
            "shards_missing".into(),
            serde_json::to_string(&m).unwrap_or_default(),
        );
    }
    let mut log = LogWriter::create(out, &config)?;
    for a in &reference.header.attachments {
        log.attach(&a.name, &a.data)?;
    }

    // 4. The analytic side, as the run computed it.
    let mut written: Result<(), Error> = Ok(());
    let analytic = prepared.analytic_pass(
        &design,
        true,
        &mut |kk, mean, cov| {
            if written.is_ok() {
                written = log.write_analytic(kk as u64, mean, cov);
            }
        },
        &mut (),
    )?;
    written?;

    // 5. The fold, shard by shard in index order.
    let mut settings = prepared.ensemble_settings(&design.checkpoints, Execution::Serial);
    settings.blocks = None;
    let steps = scenario.grid.steps();
    let has_h = scenario.model.h().is_some();
    let (epochs, meas_epochs, checkpoints) = settings.recorded_epochs(steps, has_h)?;
    let (n, m) = (prepared.n(), scenario.model.measurement_names().len());
    let mut all = EpochAccumulators::new(epochs, n);
    let mut meas = EpochAccumulators::new(meas_epochs, m);
    let mut totals = TotalsFold::new(n, checkpoints.len(), settings.sample_cap);
    // The last block merged at each epoch and how many: each epoch takes every block once,
    // strictly in order.
    let mut last_block: Vec<Seen> = vec![Seen::default(); all.epochs().len()];
    let mut last_meas: Vec<Seen> = vec![Seen::default(); meas.epochs().len()];
    let mut blocks_folded = 0;
    ask(observer, 0, use_files.len())?;
    for (done, f) in use_files.iter().enumerate() {
        blocks_folded += f.plan.blocks.len();
        fold_shard(
            f,
            &mut FoldState {
                all: &mut all,
                meas: &mut meas,
                totals: &mut totals,
                last_block: &mut last_block,
                last_meas: &mut last_meas,
                log: &mut log,
                n,
                m,
                steps,
                checkpoints: checkpoints.len(),
                keep_runs: config.keep_runs,
            },
        )?;
        if let Some(e) = last_block
            .iter()
            .chain(&last_meas)
            .position(|s| s.count != blocks_folded)
        {
            return Err(refuse(
                &f.shown,
                TOPIC_SHARD_SEGMENTS,
                format!("lacks block moments at recorded epoch #{e}: the shard log is incomplete"),
            ));
        }
        ask(observer, done + 1, use_files.len())?;
    }

    // 6. The ensemble's records, its evidence and its verdict.
    let mut at_checkpoints: Vec<Moments> = Vec::new();
    let mut at_meas: Vec<Moments> = Vec::new();
    let is_checkpoint = |k: usize| checkpoints.binary_search(&k).is_ok();
    all.emit(steps, &mut |mo| {
        if is_checkpoint(mo.step) {
            at_checkpoints.push(mo.clone());
        }
        log.write_ensemble(mo.step as u64, mo.runs, &mo.mean, &mo.cov)
    })?;
    meas.emit(steps, &mut |mo| {
        if is_checkpoint(mo.step) {
            at_meas.push(mo.clone());
        }
        log.write_measurement_moments(mo.step as u64, mo.runs, &mo.mean, &mo.cov)
    })?;
    let runs = totals.runs();
    let (joint, sample) = totals.finish(&checkpoints);
    let result = EnsembleResult {
        runs_requested: cfg0.runs,
        runs_completed: runs,
        steps_completed: steps,
        interrupted: false,
        seed: cfg0.seed,
        epochs: Vec::new(),
        checkpoint_steps: checkpoints,
        joint,
        sample,
        measurement_epochs: Vec::new(),
        kept: Vec::new(),
        simd: SimdPath::detect(),
    };
    let evidence = Evidence::from_streamed(&result, n, at_checkpoints, at_meas);
    let input = prepared.acceptance_input_with(&evidence, &design, &analytic);
    let report = try_evaluate_with(
        &input,
        scenario.acceptance.alpha,
        &AcceptanceConfig::default(),
    )?;
    write_checkpoints(&mut log, &evidence)?;
    write_acceptance(&mut log, &report)?;
    let status = if missing.is_empty() {
        Status::Complete
    } else {
        Status::Partial
    };
    log.finish(status, runs)?;
    Ok(MergeOutcome {
        out: out.to_path_buf(),
        runs,
        runs_requested: cfg0.runs,
        shards: k,
        merged: use_files.len(),
        missing,
        scenario: scenario.name.clone(),
        report,
    })
}

/// The blocks an epoch has taken.
#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    last: Option<usize>,
    count: usize,
}

/// What folding a shard updates.
struct FoldState<'a> {
    all: &'a mut EpochAccumulators,
    meas: &'a mut EpochAccumulators,
    totals: &'a mut TotalsFold,
    last_block: &'a mut [Seen],
    last_meas: &'a mut [Seen],
    log: &'a mut LogWriter,
    n: usize,
    m: usize,
    steps: usize,
    checkpoints: usize,
    keep_runs: u64,
}

/// Checks that the epochs `got` are the contiguous run `acc.epochs()[offset..]` and that each
/// takes `block` after the blocks it took before.
fn place(
    acc: &EpochAccumulators,
    last: &mut [Seen],
    got: &[usize],
    block: usize,
) -> Result<usize, String> {
    let Some(&first) = got.first() else {
        return Ok(0);
    };
    let offset = acc
        .position(first)
        .ok_or_else(|| format!("epoch {first} is not a recorded epoch of the run"))?;
    let want = acc.epochs().get(offset..offset + got.len());
    if want != Some(got) {
        return Err("its epochs are not the run's recorded epochs".into());
    }
    for slot in &mut last[offset..offset + got.len()] {
        if slot.last.is_some_and(|b| b >= block) {
            return Err(format!("block {block} comes twice or out of order"));
        }
        slot.last = Some(block);
        slot.count += 1;
    }
    Ok(offset)
}

/// Folds one shard's records into `st` and copies its kept runs' messages.
fn fold_shard(f: &ShardFile, st: &mut FoldState<'_>) -> Result<(), Error> {
    let bytes = read_bytes(&f.path, &f.shown)?;
    let (summary, _) = LogHeader::parse(&bytes).map_err(|e| e.in_file(&f.shown))?;
    let missing = crate::log::reader::missing_crcs(&bytes, &summary);
    if !missing.is_empty() {
        return Err(refuse(
            &f.shown,
            "",
            format!(
                "has no CRC for {}: a shard log written by truthsim has them all; this one was \
                 changed and cannot be merged exactly",
                missing.join(", ")
            ),
        ));
    }
    let dt_ns = f.header.config.dt_ns.max(1);
    let mut next_totals = f.plan.blocks.start;
    let mut io: Result<(), Error> = Ok(());
    let blocks = f.plan.blocks.clone();
    let damaged =
        |topic: &str, why: String| InputError::at(topic, format!("a damaged shard record: {why}"));
    for_each_message(&bytes, &summary, |channel, header, data| {
        if io.is_err() {
            return Ok(());
        }
        match channel.topic.as_str() {
            TOPIC_SHARD_SEGMENTS => {
                let r = record::decode_segment(data, st.n, st.m, st.steps as u64)?;
                if !blocks.contains(&r.block) {
                    return Err(damaged(
                        TOPIC_SHARD_SEGMENTS,
                        format!("block {} is not in the shard's blocks", r.block),
                    ));
                }
                let p = r.view();
                let e0 = place(st.all, st.last_block, p.epochs, p.block)
                    .map_err(|w| damaged(TOPIC_SHARD_SEGMENTS, w))?;
                let m0 = place(st.meas, st.last_meas, p.meas_epochs, p.block)
                    .map_err(|w| damaged(TOPIC_SHARD_SEGMENTS, w))?;
                st.all.merge(e0, p.runs, p.mean, p.m2);
                st.meas.merge(m0, p.runs, p.meas_mean, p.meas_m2);
            }
            TOPIC_SHARD_BLOCKS => {
                let r = record::decode_totals(data, st.n, st.checkpoints)?;
                if r.block != next_totals || r.checkpoints != st.checkpoints {
                    return Err(damaged(
                        TOPIC_SHARD_BLOCKS,
                        format!(
                            "block {} (over {} checkpoints) where block {next_totals} over {} was \
                             expected",
                            r.block, r.checkpoints, st.checkpoints
                        ),
                    ));
                }
                next_totals += 1;
                st.totals.add(&r.view());
            }
            topic => {
                if let Some(run) = schema::parse_run_topic(topic)
                    && run < st.keep_runs
                {
                    io = st
                        .log
                        .write_run_state_bytes(run, header.log_time / dt_ns, data);
                }
            }
        }
        Ok(())
    })
    .map_err(|e| e.in_file(&f.shown))?;
    io?;
    if next_totals != blocks.end {
        return Err(refuse(
            &f.shown,
            TOPIC_SHARD_BLOCKS,
            format!(
                "holds the totals of blocks {}…{} of {}…{}: the shard log is incomplete",
                blocks.start,
                next_totals as i64 - 1,
                blocks.start,
                blocks.end - 1
            ),
        ));
    }
    Ok(())
}
