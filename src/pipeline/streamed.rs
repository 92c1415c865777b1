//! The streamed run: the discretization, the analytic side and the engine walk through the
//! steps together, one segment at a time, so nothing grows with the number of steps.
//!
//! Owns the [`SegmentSource`] of a run — each segment is discretized once (exactly, and again
//! for the simulated side when a `[mutation]` changes it), propagated by the analytic side in
//! the first wave, packed for the kernel, and kept for later waves only when they all fit a
//! memory budget — and the analytic-only pass of `check` and `analytic`. The policy of waves
//! and segments is the engine runner's; the mathematics is `discrete`'s and `propagate`'s.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use super::{Design, Prepared};
use crate::discrete::{
    DiscretizationReport, Discretizer, QdMethod, Segment, SegmentReport, StepData,
};
use crate::engine::kernel::{PackedSegment, PackedStep};
use crate::engine::runner::{
    SegmentSource, replay_streamed_on, run_streamed_on, step_bytes_estimate,
};
use crate::engine::{
    CheckpointSample, Collect, EngineModel, EnsembleResult, EpochVisitor, Execution, Flow,
    Observer, StackedMoments,
};
use crate::error::{Error, InputError};
use crate::filter::augment::engine_model;
use crate::filter::ride::{
    FilterAnalytic, FilterRecords, FilterSide, FilterTarget, SplitSink, split_result,
};
use crate::moments::Moments;
use crate::propagate::{AnalyticPlan, AnalyticSide, AnalyticStream, MomentVisitor};
use crate::scenario::Scenario;

/// Memory the packed segments may take to be kept for the later waves of a many-wave run
/// (beyond it they are computed again for each wave).
const CACHE_BYTES: usize = 256 << 20;

/// Memory one analytic-only segment may take.
const ANALYTIC_SEGMENT_BYTES: usize = 8 << 20;

/// The analytic records (μ_k, P_k at the recorded epochs) a streamed run produces, in step
/// order, for the sink to take when their segment is done.
pub type AnalyticRecords = Mutex<VecDeque<Moments>>;

/// The analytic plan of a run under `design`: record at the scenario's cadence (or not at all),
/// keep the checkpoints, the joint steps, and the steps k whose k + 1 is a checkpoint too (the
/// one-step innovations).
fn analytic_plan(p: &Prepared, design: &Design, record: bool) -> AnalyticPlan {
    let steps = p.scenario.grid.steps();
    let c = &design.checkpoints;
    AnalyticPlan {
        record_every: if record {
            p.scenario.record_every.max(1)
        } else {
            0
        },
        checkpoints: c.clone(),
        joint: if design.joint.len() >= 2 {
            design.joint.clone()
        } else {
            Vec::new()
        },
        innovation_steps: c
            .iter()
            .copied()
            .filter(|&k| k < steps && c.binary_search(&(k + 1)).is_ok())
            .collect(),
    }
}

fn stream_of(p: &Prepared, plan: AnalyticPlan) -> AnalyticStream {
    let m = &p.scenario.model;
    AnalyticStream::new(m.x0_mean(), m.p0().as_ref(), p.scenario.grid.steps(), plan)
}

/// The design filters riding along a run, and where their analytic records go.
type Riding<'p> = (FilterSide<'p>, &'p FilterRecords);

/// The segments of a run for the engine, with the analytic side on the way.
struct RunSource<'p> {
    prepared: &'p Prepared,
    exact: Discretizer<'p>,
    sim: Option<Discretizer<'p>>,
    lti: Option<Arc<PackedStep>>,
    stream: Option<AnalyticStream>,
    records: &'p AnalyticRecords,
    /// Kept packed segments (many waves within the cache budget), in order.
    cache: Option<Vec<Arc<PackedSegment>>>,
    /// A segment the engine is done with, whose buffers the next one reuses.
    spare: Option<PackedSegment>,
    /// The last exact segment, whose buffers the next one reuses.
    spare_exact: Option<Segment>,
    /// What the exact segments reported so far (the simulated side's go into `sim_done`).
    done: SegmentReport,
    sim_done: SegmentReport,
    /// The design filters riding along, and their analytic records.
    filters: Option<Riding<'p>>,
}

impl SegmentSource for RunSource<'_> {
    fn n_steps(&self) -> usize {
        self.exact.n_steps()
    }

    fn step_bytes(&self) -> usize {
        let n = match &self.filters {
            Some((f, _)) => f.layout().n_aug(),
            None => self.exact.n(),
        };
        if self.exact.is_constant() && self.filters.is_none() {
            0
        } else {
            step_bytes_estimate(n)
        }
    }

    fn waves(&mut self, waves: usize) {
        let total = self.step_bytes().saturating_mul(self.n_steps());
        self.cache = (waves > 1 && total <= CACHE_BYTES).then(Vec::new);
    }

    fn segment(&mut self, k0: usize, k1: usize, wave: usize) -> Result<Arc<PackedSegment>, Error> {
        if wave > 0
            && let Some(seg) = self
                .cache
                .as_ref()
                .and_then(|c| c.iter().find(|s| s.k0() == k0 && s.k1() == k1))
        {
            return Ok(seg.clone());
        }
        let (exact, done) = self.exact.segment_into(k0, k1, self.spare_exact.take())?;
        self.done.absorb(&done);
        if wave == 0
            && let Some(stream) = &mut self.stream
        {
            let mut out = Vec::new();
            stream.advance(&exact, &mut |k, mean, cov| {
                out.push(Moments {
                    step: k,
                    runs: 0,
                    mean: mean.to_vec(),
                    cov: cov.to_vec(),
                })
            });
            self.records
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .extend(out);
        }
        let sim = self.prepared.simulated_segment(&exact, self.sim.as_ref())?;
        let (seg, exact) = match sim {
            Some((s, done)) => {
                self.sim_done.absorb(&done);
                (s, Some(exact))
            }
            None => (exact, None),
        };
        let packed = Arc::new(match &mut self.filters {
            Some((side, records)) => {
                let truth = exact.as_ref().unwrap_or(&seg);
                side.segment(&seg, truth, wave, records, self.spare.take())?
            }
            None => {
                if seg.is_constant() && self.lti.is_none() {
                    self.lti = Some(Arc::new(PackedStep::of(
                        seg.lti_step().expect("an LTI segment has its step"),
                        seg.n(),
                    )));
                }
                PackedSegment::refill(self.spare.take(), &seg, self.lti.as_ref())
            }
        });
        if let Some(cache) = &mut self.cache {
            cache.push(packed.clone());
        }
        self.spare_exact = Some(exact.unwrap_or(seg));
        Ok(packed)
    }

    fn recycle(&mut self, seg: Arc<PackedSegment>) {
        if self.cache.is_none()
            && let Ok(seg) = Arc::try_unwrap(seg)
        {
            self.spare = Some(seg);
        }
    }
}

/// What a streamed run hands back: the engine's result, the analytic side the tests need, and
/// what the segments of the exact and of the simulated discretization reported (the paths the
/// steps took, the audit methods' positive-part note).
#[derive(Debug)]
pub struct Streamed {
    /// The ensemble (its epochs, measurements and kept runs went to the sink).
    pub ensemble: EnsembleResult,
    /// μ_k, P_k at the checkpoints, the joint blocks, the innovation steps.
    pub analytic: AnalyticSide,
    /// The exact discretization's segments.
    pub exact: SegmentReport,
    /// The simulated side's segments (empty unless a mutation discretizes it otherwise).
    pub simulated: SegmentReport,
    /// The design filters' part of the run (empty without `[[filter]]`), in scenario order.
    pub filters: Vec<FilterRun>,
}

/// The callback of a replay with filters: `visit(k, x_k, y_k, x̂_k)`, y only at measurement
/// epochs, x̂ of every design filter in scenario order.
pub type FilterReplayVisitor<'a> =
    dyn FnMut(usize, &[f64], Option<&[f64]>, &[f64]) -> Result<(), Error> + 'a;

/// One design filter's part of a streamed run.
#[derive(Debug, Clone)]
pub struct FilterRun {
    /// The analytic side: μ_e, P_e, P̂ at the checkpoints, the cross-epoch covariances.
    pub analytic: FilterAnalytic,
    /// The ensemble's error moments at the checkpoints.
    pub errors: Vec<crate::moments::Moments>,
    /// The ensemble's innovation moments at the checkpoints that are measurement epochs.
    pub innovations: Vec<crate::moments::Moments>,
    /// The error stacked over the checkpoints.
    pub joint: StackedMoments,
    /// The errors of the first runs at the checkpoints.
    pub sample: CheckpointSample,
}

impl Prepared {
    /// Runs the ensemble streamed through time on the design's checkpoints: the ensemble's
    /// finished moments and kept states (every `keep_every` epochs, the last one and every
    /// measurement epoch) go to `sink`, the analytic records (μ_k, P_k at the
    /// recorded epochs) to `records`, in step order, ready before the sink hears that their
    /// segment is done.
    ///
    /// # Errors
    /// As [`run_streamed`](crate::engine::run_streamed): invalid settings, a numerical failure of a segment's
    /// discretization, the sink's errors.
    pub fn stream(
        &self,
        design: &Design,
        execution: Execution,
        keep_every: usize,
        observer: &mut dyn Observer,
        sink: &mut dyn FilterTarget,
        records: &AnalyticRecords,
    ) -> Result<Streamed, Error> {
        self.stream_with(design, execution, keep_every, observer, sink, records, None)
    }

    /// [`stream`](Self::stream) with the design filters' analytic records (μ_e, P_e, P̂ at the
    /// recorded epochs) going to `filter_records`, in step order, like `records` (None: not
    /// recorded; the checkpoints' analysis is kept either way).
    ///
    /// # Errors
    /// As [`stream`](Self::stream); a shard of a scenario with filters is an input error.
    #[allow(clippy::too_many_arguments)]
    pub fn stream_with(
        &self,
        design: &Design,
        execution: Execution,
        keep_every: usize,
        observer: &mut dyn Observer,
        sink: &mut dyn FilterTarget,
        records: &AnalyticRecords,
        filter_records: Option<&FilterRecords>,
    ) -> Result<Streamed, Error> {
        let unrecorded = FilterRecords::default();
        let record = filter_records.is_some();
        let filter_records = filter_records.unwrap_or(&unrecorded);
        let (exact, sim) = self.discretizers()?;
        let (model, filters) = self.engine_model(design, filter_records, record)?;
        let mut source = RunSource {
            prepared: self,
            exact,
            sim,
            lti: None,
            stream: Some(stream_of(self, analytic_plan(self, design, true))),
            records,
            cache: None,
            spare: None,
            spare_exact: None,
            done: SegmentReport::default(),
            sim_done: SegmentReport::default(),
            filters,
        };
        let mut cfg = self.ensemble_settings(&design.checkpoints, execution);
        cfg.keep_every = keep_every;
        let (mut ensemble, split) = match source.filters.as_ref().map(|(f, _)| f.layout().clone()) {
            Some(layout) => {
                let mut split = SplitSink::new(sink, &layout, &design.checkpoints);
                let r = run_streamed_on(&model, &mut source, &cfg, &mut split, observer)?;
                let (errors, innovations) = (split.errors, split.innovations);
                (r, Some((layout, errors, innovations)))
            }
            None => (
                run_streamed_on(&model, &mut source, &cfg, sink, observer)?,
                None,
            ),
        };
        let mut filters = Vec::new();
        if let Some((layout, errors, innovations)) = split {
            let stacks = split_result(&mut ensemble, &layout);
            let analytic = source
                .filters
                .take()
                .map(|(f, _)| f.finish())
                .unwrap_or_default();
            for (((a, e), i), (joint, sample)) in analytic
                .into_iter()
                .zip(errors)
                .zip(innovations)
                .zip(stacks)
            {
                filters.push(FilterRun {
                    analytic: a,
                    errors: e,
                    innovations: i,
                    joint,
                    sample,
                });
            }
        }
        Ok(Streamed {
            ensemble,
            analytic: source
                .stream
                .take()
                .map(AnalyticStream::finish)
                .unwrap_or_default(),
            exact: source.done,
            simulated: source.sim_done,
            filters,
        })
    }

    /// The kernel form of the run: the truth alone, or with its design filters riding along
    /// (their walks recording every `record_every` epochs into `filter_records` when `record`).
    fn engine_model<'p>(
        &'p self,
        design: &Design,
        filter_records: &'p FilterRecords,
        record: bool,
    ) -> Result<(EngineModel, Option<Riding<'p>>), Error> {
        let s = &self.scenario;
        if s.filters.is_empty() {
            return Ok((EngineModel::of(&s.model), None));
        }
        if self.shard().is_some() {
            return Err(InputError::at(
                "filter",
                "a shard of a scenario with [[filter]] tables is not supported yet: run it whole",
            )
            .into());
        }
        let (model, layout) = engine_model(&s.model, &s.filters);
        let side = FilterSide::new(
            &s.model,
            &s.grid,
            s.measurement_every,
            &s.filters,
            layout,
            s.record_every.max(1),
            &design.checkpoints,
            &design.joint,
        )?;
        let side = if record { side } else { side.without_records() };
        Ok((model, Some((side, filter_records))))
    }

    /// Replays run `run` of the simulated side alone, one segment at a time:
    /// `visit(k, x_k, y_k)` at every epoch (bit for bit the run inside the ensemble).
    ///
    /// # Errors
    /// A numerical failure of the discretization, `visit`'s errors.
    pub fn replay(&self, run: u64, visit: &mut EpochVisitor<'_>) -> Result<(), Error> {
        self.replay_with_filters(run, &mut |k, x, y, _| visit(k, x, y))
    }

    /// [`replay`](Self::replay) with the design filters' estimates:
    /// `visit(k, x_k, y_k, x̂_k)`, x̂ of every filter in scenario order (posterior at
    /// measurement epochs; x̂ = T x − e of the run's own error e), bit for bit the run inside
    /// the ensemble.
    ///
    /// # Errors
    /// As [`replay`](Self::replay).
    pub fn replay_with_filters(
        &self,
        run: u64,
        visit: &mut FilterReplayVisitor<'_>,
    ) -> Result<(), Error> {
        let (exact, sim) = self.discretizers()?;
        let records = AnalyticRecords::default();
        let filter_records = FilterRecords::default();
        let design = Design {
            checkpoints: Vec::new(),
            joint: Vec::new(),
            normality: Vec::new(),
        };
        let (model, filters) = self.engine_model(&design, &filter_records, false)?;
        let (n, m) = (self.n(), self.scenario.model.m());
        let mut source = RunSource {
            prepared: self,
            exact,
            sim,
            lti: None,
            stream: None,
            records: &records,
            cache: None,
            spare: None,
            spare_exact: None,
            done: SegmentReport::default(),
            sim_done: SegmentReport::default(),
            filters,
        };
        let cfg = self.ensemble_settings(&[], Execution::Serial);
        let designs = &self.scenario.filters;
        let mut x_hat = Vec::new();
        replay_streamed_on(&model, &mut source, &cfg, run, &mut |k, x, y| {
            x_hat.clear();
            let mut at = n;
            for d in designs {
                let t = &d.t;
                for a in 0..d.m_d() {
                    let tx: f64 = (0..n).map(|j| t[(a, j)] * x[j]).sum();
                    x_hat.push(tx - x[at + a]);
                }
                at += d.m_d();
            }
            visit(k, &x[..n], y.map(|y| &y[..m]), &x_hat)
        })
    }

    /// Simulates the ensemble streamed through time on the design's checkpoints, collecting its
    /// recorded moments and kept runs in memory, with the analytic side the tests need.
    ///
    /// # Errors
    /// As [`stream`](Self::stream).
    pub fn simulate(
        &self,
        design: &Design,
        execution: Execution,
        observer: &mut dyn Observer,
    ) -> Result<(EnsembleResult, AnalyticSide), Error> {
        let (ensemble, analytic, _) = self.simulate_with_filters(design, execution, observer)?;
        Ok((ensemble, analytic))
    }

    /// [`simulate`](Self::simulate) with the design filters' part of the run (empty without
    /// `[[filter]]`), for their verdicts ([`filter_verdicts`](super::filter_verdicts)).
    ///
    /// # Errors
    /// As [`stream`](Self::stream).
    pub fn simulate_with_filters(
        &self,
        design: &Design,
        execution: Execution,
        observer: &mut dyn Observer,
    ) -> Result<(EnsembleResult, AnalyticSide, Vec<FilterRun>), Error> {
        let mut sink = Collect::new(self.n(), self.scenario.grid.steps());
        let records = AnalyticRecords::default();
        let s = self.stream(design, execution, 1, observer, &mut sink, &records)?;
        Ok((sink.into_result(s.ensemble), s.analytic, s.filters))
    }

    /// The analytic side alone (for `check`), one segment at a time, calling
    /// `emit(k, μ_k, P_k)` at the recorded epochs when `record`; the observer may stop it
    /// between segments.
    ///
    /// # Errors
    /// A numerical failure of a segment's discretization; [`Error::Interrupted`] when the
    /// observer stopped it.
    pub fn analytic_pass(
        &self,
        design: &Design,
        record: bool,
        emit: &mut MomentVisitor<'_>,
        observer: &mut dyn Observer,
    ) -> Result<AnalyticSide, Error> {
        let plan = analytic_plan(self, design, record);
        Ok(walk_analytic(&self.scenario, QdMethod::Exact, plan, emit, observer)?.side)
    }

    /// The analytic side of `design` alone, with no observer.
    ///
    /// # Errors
    /// As [`analytic_pass`](Self::analytic_pass).
    pub fn analytic_side(&self, design: &Design) -> Result<AnalyticSide, Error> {
        self.analytic_pass(design, false, &mut |_, _, _| {}, &mut ())
    }
}

/// What [`walk_analytic`] produced.
#[derive(Debug)]
pub struct AnalyticWalk {
    /// The discretization's report (paths, description, notes).
    pub report: DiscretizationReport,
    /// The first step's Φ, Qd, L.
    pub first: StepData,
    /// What the plan asked to keep.
    pub side: AnalyticSide,
}

/// The analytic side of scenario `s` discretized by `method`, walked one segment at a time
/// (memory independent of the number of steps): `emit(k, μ_k, P_k)` at the plan's recorded
/// epochs, the plan's checkpoints kept. The observer may stop it between segments.
///
/// # Errors
/// A numerical failure of a segment's discretization; [`Error::Interrupted`] when the observer
/// stopped it.
pub fn walk_analytic(
    s: &Scenario,
    method: QdMethod,
    plan: AnalyticPlan,
    emit: &mut MomentVisitor<'_>,
    observer: &mut dyn Observer,
) -> Result<AnalyticWalk, Error> {
    let disc = Discretizer::new(&s.model, &s.grid, method)?;
    let steps = disc.n_steps();
    let len = if disc.is_constant() {
        8192
    } else {
        (ANALYTIC_SEGMENT_BYTES / step_bytes_estimate(disc.n())).clamp(64, 16_384)
    };
    let m = &s.model;
    let mut stream = AnalyticStream::new(m.x0_mean(), m.p0().as_ref(), steps, plan);
    if observer.on_start(0) == Flow::Stop {
        return Err(Error::Interrupted);
    }
    let mut first = disc.lti_step().map(|s| (**s).clone());
    let mut done = SegmentReport::default();
    let mut k0 = 0;
    loop {
        let k1 = (k0 + len).min(steps);
        let (seg, seg_done) = disc.segment(k0, k1)?;
        done.absorb(&seg_done);
        if first.is_none() && !seg.is_empty() {
            let st = seg.step(0);
            first = Some(StepData {
                phi: st.phi.to_vec(),
                qd: st.qd.to_vec(),
                factor: st.factor.to_vec(),
            });
        }
        stream.advance(&seg, emit);
        if k1 == steps {
            break;
        }
        if observer.on_progress(0, 0) == Flow::Stop {
            return Err(Error::Interrupted);
        }
        k0 = k1;
    }
    Ok(AnalyticWalk {
        report: disc.report(Some(&done)),
        first: first.expect("a grid has at least one step"),
        side: stream.finish(),
    })
}
