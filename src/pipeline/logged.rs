//! The logged run: what `truthsim run` does between creating the log and finishing it.
//!
//! Owns the log's side of a streamed run: a [`LogSink`] turns the engine's finished moments,
//! the analytic records and the kept runs' states into log records, segment by segment, and a
//! log thread encodes, compresses and writes them while the engine goes on (a bounded queue
//! between them keeps memory flat); the acceptance tests run while the last records are
//! written. Records reach the file in the order the sink was called, which depends on nothing
//! but the run: the log's bytes are the same at any thread count.

use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

use super::row_major;
use super::streamed::AnalyticRecords;
use super::{
    Design, Evidence, FilterRun, FilterVerdicts, Prepared, filter_verdicts, write_acceptance,
    write_checkpoints, write_filter_checkpoints, write_filter_verdicts,
};
use crate::acceptance::{AcceptanceConfig, AcceptanceReport, try_evaluate_family};
use crate::engine::{BlockSegment, BlockTotals, EnsembleResult, EnsembleSink, Execution, Observer};
use crate::error::Error;
use crate::filter::ride::{FilterRecords, FilterTarget};
use crate::log::LogWriter;
use crate::log::schema::filter_topic;
use crate::moments::Moments;
use crate::shard::record::{self, SHARD_ENCODING};
use crate::timing;

/// Batches of records the engine may be ahead of the log thread (one batch per segment).
const QUEUE_BATCHES: usize = 4;

/// Shard records a batch may hold before it is sent on within a segment (so a shard of many
/// blocks keeps its memory bounded).
const SHARD_BATCH_BYTES: usize = 8 << 20;

/// One record of the streamed part of the log.
#[derive(Debug)]
enum Record {
    Analytic(Moments),
    Ensemble(Moments),
    Measurement(Moments),
    Kept {
        run: u64,
        step: usize,
        x: Vec<f64>,
        y: Option<Vec<f64>>,
    },
    /// A design filter's moments (error, analytic or reported) on its topic.
    FilterMoments {
        topic: String,
        m: Moments,
    },
    /// A design filter on a kept run: its estimate and its error.
    FilterRun {
        topic: String,
        run: u64,
        step: usize,
        x_hat: Vec<f64>,
        e: Vec<f64>,
    },
    /// A shard record (`crate::shard::record`).
    Shard {
        topic: &'static str,
        step: usize,
        bytes: Vec<u8>,
    },
}

/// Writes batches of records in order until the queue closes or a write fails.
fn write_records(log: &mut LogWriter, rx: Receiver<Vec<Record>>) -> Result<(), Error> {
    for batch in rx {
        for r in batch {
            match r {
                Record::Analytic(m) => log.write_analytic(m.step as u64, &m.mean, &m.cov)?,
                Record::Ensemble(m) => {
                    log.write_ensemble(m.step as u64, m.runs, &m.mean, &m.cov)?
                }
                Record::Measurement(m) => {
                    log.write_measurement_moments(m.step as u64, m.runs, &m.mean, &m.cov)?
                }
                Record::Kept { run, step, x, y } => {
                    log.write_run_state(run, step as u64, &x, y.as_deref())?
                }
                Record::FilterMoments { topic, m } => {
                    log.write_filter_moments(&topic, m.step as u64, m.runs, &m.mean, &m.cov)?
                }
                Record::FilterRun {
                    topic,
                    run,
                    step,
                    x_hat,
                    e,
                } => {
                    let msg = FilterRunMsg {
                        t: log.config().time(step as u64),
                        step: step as u64,
                        run,
                        x_hat: &x_hat,
                        e: &e,
                    };
                    log.write_filter(&topic, step as u64, &msg, &[&x_hat, &e])?
                }
                Record::Shard { topic, step, bytes } => {
                    log.write_raw(topic, SHARD_ENCODING, step as u64, &bytes)?
                }
            }
        }
    }
    Ok(())
}

/// `/filter/<f>/runs/<i>/error`.
#[derive(serde::Serialize)]
struct FilterRunMsg<'a> {
    t: f64,
    step: u64,
    run: u64,
    x_hat: &'a [f64],
    e: &'a [f64],
}

/// The sink of a logged run: batches of records to the log thread, and the moments the
/// acceptance tests need kept aside.
struct LogSink<'a> {
    /// The design filters: name and T (for x̂ = T x − e), and their analytic records.
    filters: Vec<(String, &'a faer::Mat<f64>)>,
    filter_records: &'a FilterRecords,

    tx: Option<SyncSender<Vec<Record>>>,
    batch: Vec<Record>,
    analytic: &'a AnalyticRecords,
    record_every: usize,
    steps: usize,
    checkpoints: &'a [usize],
    /// Ensemble and measurement moments at the checkpoints.
    at_checkpoints: Vec<Moments>,
    measurements: Vec<Moments>,
    /// Whether the blocks' moments are recorded for a merge (a shard's log).
    shard: bool,
    /// Bytes of shard records in `batch`.
    shard_bytes: usize,
    /// Every recorded ensemble and measurement epoch as well, when the caller asked for them
    /// ([`Prepared::run_logged_collecting`]).
    collected: Option<(Vec<Moments>, Vec<Moments>)>,
}

impl LogSink<'_> {
    fn send(&mut self) -> Result<(), Error> {
        self.shard_bytes = 0;
        let batch = std::mem::take(&mut self.batch);
        if batch.is_empty() {
            return Ok(());
        }
        match &self.tx {
            Some(tx) if tx.send(batch).is_ok() => Ok(()),
            // The log thread stopped on an error; it is returned when the thread is joined.
            _ => Err(Error::io(
                "writing the log",
                std::io::Error::other("the log writer stopped"),
            )),
        }
    }
}

impl EnsembleSink for LogSink<'_> {
    fn segment_started(&mut self, _k0: usize, k1: usize, _wave: usize) -> Result<(), Error> {
        // The previous segment's records, then this segment's analytic records (computed when
        // the segment was fetched), so the log thread writes them while the engine runs it.
        self.send()?;
        let mut q = self
            .analytic
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        while q.front().is_some_and(|m| m.step <= k1) {
            let m = q.pop_front().expect("a front record");
            self.batch.push(Record::Analytic(m));
        }
        drop(q);
        let mut q = self
            .filter_records
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        while q.front().is_some_and(|(_, m)| m.step <= k1) {
            let (f, m) = q.pop_front().expect("a front record");
            let name = &self.filters[f].0;
            let (e_cov, p_cov) = (row_major(&m.error_cov), row_major(&m.reported));
            self.batch.push(Record::FilterMoments {
                topic: filter_topic(name, "analytic/moments"),
                m: Moments {
                    step: m.step,
                    runs: 0,
                    mean: m.error_mean.clone(),
                    cov: e_cov,
                },
            });
            self.batch.push(Record::FilterMoments {
                topic: filter_topic(name, "reported/moments"),
                m: Moments {
                    step: m.step,
                    runs: 0,
                    mean: vec![0.0; m.error_mean.len()],
                    cov: p_cov,
                },
            });
        }
        drop(q);
        self.send()
    }

    fn epoch(&mut self, m: &Moments) -> Result<(), Error> {
        if self.checkpoints.binary_search(&m.step).is_ok() {
            self.at_checkpoints.push(m.clone());
        }
        if let Some((epochs, _)) = &mut self.collected {
            epochs.push(m.clone());
        }
        self.batch.push(Record::Ensemble(m.clone()));
        Ok(())
    }

    fn measurement(&mut self, m: &Moments) -> Result<(), Error> {
        if self.checkpoints.binary_search(&m.step).is_ok() {
            self.measurements.push(m.clone());
        }
        if let Some((_, meas)) = &mut self.collected {
            meas.push(m.clone());
        }
        self.batch.push(Record::Measurement(m.clone()));
        Ok(())
    }

    fn block_segment(&mut self, part: &BlockSegment<'_>) -> Result<(), Error> {
        let first = part.epochs.first().or(part.meas_epochs.first());
        if let (true, Some(&step)) = (self.shard, first) {
            let mut bytes = Vec::new();
            record::encode_segment(part, &mut bytes);
            self.shard_bytes += bytes.len();
            self.batch.push(Record::Shard {
                topic: record::TOPIC_SHARD_SEGMENTS,
                step,
                bytes,
            });
            if self.shard_bytes > SHARD_BATCH_BYTES {
                return self.send();
            }
        }
        Ok(())
    }

    fn block_totals(&mut self, totals: &BlockTotals<'_>) -> Result<(), Error> {
        if self.shard {
            let mut bytes = Vec::new();
            record::encode_totals(totals, &mut bytes);
            self.batch.push(Record::Shard {
                topic: record::TOPIC_SHARD_BLOCKS,
                step: self.steps,
                bytes,
            });
        }
        Ok(())
    }

    fn kept(&mut self, run: u64, step: usize, x: &[f64], y: Option<&[f64]>) -> Result<(), Error> {
        // Kept runs follow the moment topics' cadence, plus every measurement epoch.
        if step.is_multiple_of(self.record_every) || step == self.steps || y.is_some() {
            self.batch.push(Record::Kept {
                run,
                step,
                x: x.to_vec(),
                y: y.map(<[f64]>::to_vec),
            });
        }
        Ok(())
    }
}

impl FilterTarget for LogSink<'_> {
    fn filter_error(&mut self, f: usize, m: &Moments) -> Result<(), Error> {
        self.batch.push(Record::FilterMoments {
            topic: filter_topic(&self.filters[f].0, "error/moments"),
            m: m.clone(),
        });
        Ok(())
    }

    fn filter_run(
        &mut self,
        f: usize,
        run: u64,
        step: usize,
        x: &[f64],
        e: &[f64],
    ) -> Result<(), Error> {
        // At the kept runs' cadence of the truth's records.
        if !(step.is_multiple_of(self.record_every) || step == self.steps) {
            return Ok(());
        }
        let t = self.filters[f].1;
        let x_hat = (0..t.nrows())
            .map(|a| (0..t.ncols()).map(|j| t[(a, j)] * x[j]).sum::<f64>() - e[a])
            .collect();
        self.batch.push(Record::FilterRun {
            topic: filter_topic(&self.filters[f].0, &format!("runs/{run}/error")),
            run,
            step,
            x_hat,
            e: e.to_vec(),
        });
        Ok(())
    }
}

/// What a logged run produced.
#[derive(Debug)]
pub struct LoggedRun {
    /// The ensemble's counts, checkpoints, joint stack and sample.
    pub ensemble: EnsembleResult,
    /// What the acceptance tests read.
    pub evidence: Evidence,
    /// The verdict; None for an interrupted run (no tests on a partial ensemble).
    pub report: Option<AcceptanceReport>,
    /// Each design filter's error tests (inside `report`) and consistency verdict (empty for
    /// an interrupted run).
    pub filters: Vec<FilterVerdicts>,
    /// Each design filter's part of the ensemble (what `check` re-runs the verdicts from).
    pub filter_runs: Vec<FilterRun>,
}

impl Prepared {
    /// What `truthsim run` does between creating the log and finishing it: the streamed run
    /// (the analytic and ensemble records written by a log thread while the engine goes on),
    /// the acceptance tests at the scenario's α on `design` while the last records are written,
    /// then the checkpoint and acceptance records. An interrupted run gets no acceptance tests
    /// (`report` None): its records are written and the caller finishes the log as partial.
    ///
    /// # Errors
    /// The run's errors and the log's I/O errors.
    pub fn run_logged(
        &self,
        log: &mut LogWriter,
        design: &Design,
        execution: Execution,
        observer: &mut dyn Observer,
    ) -> Result<LoggedRun, Error> {
        self.run_logged_collecting(log, design, execution, observer, false)
    }

    /// [`run_logged`](Self::run_logged) that, when `collect`, also keeps every recorded
    /// ensemble and measurement epoch in the result (`ensemble.epochs`,
    /// `ensemble.measurement_epochs`: the moments the log's `/ensemble/moments` and
    /// `/measurements/moments` hold), as an in-memory run does; the Python package returns
    /// them. Memory then grows with the recorded epochs.
    ///
    /// # Errors
    /// As [`run_logged`](Self::run_logged).
    pub fn run_logged_collecting(
        &self,
        log: &mut LogWriter,
        design: &Design,
        execution: Execution,
        observer: &mut dyn Observer,
        collect: bool,
    ) -> Result<LoggedRun, Error> {
        let records = AnalyticRecords::default();
        let (tx, rx) = sync_channel::<Vec<Record>>(QUEUE_BATCHES);
        let s = &self.scenario;
        let filter_records = FilterRecords::default();
        let mut sink = LogSink {
            filters: s.filters.iter().map(|d| (d.name.clone(), &d.t)).collect(),
            filter_records: &filter_records,
            tx: Some(tx),
            batch: Vec::new(),
            analytic: &records,
            record_every: s.record_every.max(1),
            steps: s.grid.steps(),
            checkpoints: &design.checkpoints,
            at_checkpoints: Vec::new(),
            measurements: Vec::new(),
            shard: self.shard().is_some(),
            shard_bytes: 0,
            collected: collect.then(Default::default),
        };
        let (written, run) = std::thread::scope(|scope| {
            let writer = std::thread::Builder::new()
                .name("truthsim-log".into())
                .spawn_scoped(scope, || write_records(log, rx));
            let writer = match writer {
                Ok(h) => h,
                Err(e) => {
                    return (
                        Err(Error::io("starting the log thread", e)),
                        Err(Error::Interrupted),
                    );
                }
            };
            let every = sink.record_every;
            let streamed = self.stream_with(
                design,
                execution,
                every,
                observer,
                &mut sink,
                &records,
                Some(&filter_records),
            );
            // The last segment's records, then close the queue.
            let flushed = sink.send();
            sink.tx = None;
            timing::mark("ensemble simulated");
            // The evidence and the verdict while the log thread writes the last records.
            let run = flushed.and(streamed).and_then(|streamed| {
                let evidence = Evidence::from_streamed(
                    &streamed.ensemble,
                    self.n(),
                    std::mem::take(&mut sink.at_checkpoints),
                    std::mem::take(&mut sink.measurements),
                );
                let filter_runs = streamed.filters.clone();
                let (report, filters) = if streamed.ensemble.interrupted {
                    (None, Vec::new())
                } else {
                    let input = self.acceptance_input_with(&evidence, design, &streamed.analytic);
                    let config = AcceptanceConfig::default();
                    let alpha = s.acceptance.alpha;
                    let filters =
                        filter_verdicts(s, design, evidence.runs, &streamed.filters, alpha);
                    let errors: Vec<_> = filters.iter().map(|f| f.errors.clone()).collect();
                    (
                        Some(try_evaluate_family(&input, &errors, alpha, &config)?),
                        filters,
                    )
                };
                timing::mark("acceptance evaluated");
                let mut ensemble = streamed.ensemble;
                if let Some((epochs, meas)) = sink.collected.take()
                    && ensemble.runs_completed > 0
                {
                    ensemble.epochs = epochs;
                    ensemble.measurement_epochs = meas;
                }
                Ok(LoggedRun {
                    ensemble,
                    evidence,
                    report,
                    filters,
                    filter_runs,
                })
            });
            let written = writer
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            (written, run)
        });
        written?;
        let run = run?;
        timing::mark("ensemble records logged");
        write_checkpoints(log, &run.evidence)?;
        timing::mark("checkpoints logged");
        if let Some(report) = &run.report {
            write_filter_checkpoints(log, &self.scenario, &run.filter_runs)?;
            timing::mark("filter checkpoints logged");
            write_filter_verdicts(log, &self.scenario, &run.filters)?;
            timing::mark("filter verdicts logged");
            write_acceptance(log, report)?;
        }
        timing::mark("acceptance logged");
        Ok(run)
    }
}
