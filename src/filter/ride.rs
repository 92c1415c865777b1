//! The design filters riding along a simulated run (`docs/filters.md` §4): what the run's
//! segment source and its sink need beyond the truth.
//!
//! Owns the run-time data flow of the filters:
//!
//! ```text
//! truth segment ──FilterSide::segment──▶ augmented segment + gains K_k      (to the kernel)
//!                          └──────────▶ analytic μ_e, P_e, P̂ (wave 0)       (to the records)
//! augmented results ──SplitSink──▶ truth moments / runs                    (to the truth's sink)
//!                              └─▶ error and innovation moments, estimates (FilterTarget)
//! EnsembleResult ──split_result──▶ the truth's joint stack and sample, and each filter's
//! ```
//!
//! The gains and P̂_k depend on no run: each filter's [`FilterWalk`] computes them once per
//! step, segment by segment (memory flat in the number of steps), for every block to share.

use std::collections::VecDeque;
use std::sync::Mutex;

use faer::Mat;

use super::analysis::{ErrorCross, FilterMoments, FilterWalk, WalkSink};
use super::augment::{Composed, DesignSteps, Layout, augment_segment};
use super::design::{DesignDynamics, FilterDesign};
use crate::discrete::Segment;
use crate::engine::kernel::PackedSegment;
use crate::engine::{
    BlockSegment, BlockTotals, CheckpointSample, EnsembleResult, EnsembleSink, Moments,
    StackedMoments,
};
use crate::error::Error;
use crate::model::{LinearModel, TimeGrid};

/// The analytic filter records of a run, `(filter, moments)` in step order, for the sink to
/// take when their segment is done.
pub type FilterRecords = Mutex<VecDeque<(usize, FilterMoments)>>;

/// What the analytic walks kept for the acceptance tests, per filter.
#[derive(Debug, Clone, Default)]
pub struct FilterAnalytic {
    /// The moments at the checkpoints (and every step kept), in step order.
    pub checkpoints: Vec<FilterMoments>,
    /// The cross-epoch error covariances between the joint steps.
    pub crossed: Vec<ErrorCross>,
    /// Per design state, the largest actual / reported σ over the steps walked.
    pub max_sigma_ratio: Vec<f64>,
}

/// The filters of a run, walked alongside its segments.
pub struct FilterSide<'m> {
    truth: &'m LinearModel,
    grid: TimeGrid,
    measurement_every: usize,
    designs: &'m [FilterDesign],
    layout: Layout,
    walks: Vec<FilterWalk<'m>>,
    /// Whether `walks` are the analytic walks (wave 0).
    analytic: bool,
    checkpoints: Vec<usize>,
    joint: Vec<usize>,
    record_every: usize,
    /// Whether the analytic moments of the recorded epochs are handed out (`without_records`
    /// turns it off; the estimates' anchors stay on the recorded epochs either way).
    records: bool,
    kept: Vec<Vec<FilterMoments>>,
    /// The analytic walks' cross-epoch covariances and σ ratios, kept when a later wave
    /// replaces them by gains-only walks.
    analytic_done: Option<Vec<(Vec<ErrorCross>, Vec<f64>)>>,
    /// The estimates' steps composed since their last anchor (carried across segments).
    composed: Composed,
}

/// Collects one walk's design steps and gains over a segment, and its moments.
struct Collector<'a> {
    md: usize,
    phi: Vec<f64>,
    input: Option<Vec<f64>>,
    gains: Vec<(usize, Vec<f64>)>,
    wants: &'a dyn Fn(usize) -> bool,
    moments: Vec<FilterMoments>,
}

impl WalkSink for Collector<'_> {
    fn design_step(&mut self, _k: usize, phi: &[f64], input: Option<&[f64]>) {
        debug_assert_eq!(phi.len(), self.md * self.md);
        self.phi.extend_from_slice(phi);
        if let Some(g) = input {
            self.input.get_or_insert_with(Vec::new).extend_from_slice(g);
        }
    }
    fn gain(&mut self, k: usize, gain: &Mat<f64>) {
        let v = (0..gain.nrows())
            .flat_map(|i| (0..gain.ncols()).map(move |j| gain[(i, j)]))
            .collect();
        self.gains.push((k, v));
    }
    fn wants_moments(&self, k: usize) -> bool {
        (self.wants)(k)
    }
    fn moments(&mut self, m: FilterMoments) {
        self.moments.push(m);
    }
}

impl<'m> FilterSide<'m> {
    /// The filters `designs` of a run of `truth` on `grid`: analytic moments recorded every
    /// `record_every` epochs (0: none) and kept at `checkpoints`, cross-epoch error
    /// covariances between the `joint` steps.
    ///
    /// # Errors
    /// A discretization failure.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        truth: &'m LinearModel,
        grid: &TimeGrid,
        measurement_every: usize,
        designs: &'m [FilterDesign],
        layout: Layout,
        record_every: usize,
        checkpoints: &[usize],
        joint: &[usize],
    ) -> Result<Self, Error> {
        let mut side = FilterSide {
            truth,
            grid: grid.clone(),
            measurement_every,
            designs,
            layout,
            walks: Vec::new(),
            analytic: true,
            checkpoints: checkpoints.to_vec(),
            joint: joint.to_vec(),
            record_every,
            records: true,
            kept: vec![Vec::new(); designs.len()],
            analytic_done: None,
            composed: Composed::start(),
        };
        side.restart(true)?;
        Ok(side)
    }

    fn restart(&mut self, analytic: bool) -> Result<(), Error> {
        if self.analytic && !self.walks.is_empty() && self.analytic_done.is_none() {
            self.analytic_done = Some(
                self.walks
                    .iter()
                    .map(|w| (w.crossed().to_vec(), w.summary().max_sigma_ratio))
                    .collect(),
            );
        }
        self.walks = self
            .designs
            .iter()
            .map(|d| {
                FilterWalk::new(
                    self.truth,
                    &self.grid,
                    self.measurement_every,
                    d,
                    analytic,
                    &self.joint,
                )
            })
            .collect::<Result<_, _>>()?;
        self.analytic = analytic;
        self.composed = Composed::start();
        Ok(())
    }

    /// The same filters without the analytic records (a replay): the estimates are still
    /// anchored on the recorded epochs, so a replayed run's estimates are its ensemble twin's
    /// bit for bit.
    pub fn without_records(mut self) -> Self {
        self.records = false;
        self
    }

    /// The layout of the augmented vectors.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The augmented steps of the simulated truth segment `seg` (steps k0 … k1 − 1; `exact`:
    /// the same steps of the exact truth, for the analysis) for wave `wave`, packed for the
    /// kernel (into the buffers of `spare`) with the gains at the measurement epochs the
    /// segment observes; in wave 0 the analytic moments of the recorded epochs go to
    /// `records`.
    ///
    /// # Errors
    /// As [`FilterWalk::advance`].
    pub fn segment(
        &mut self,
        seg: &Segment,
        exact: &Segment,
        wave: usize,
        records: &FilterRecords,
        spare: Option<PackedSegment>,
    ) -> Result<PackedSegment, Error> {
        let (k0, k1) = (seg.k0(), seg.k1());
        let first = if k0 == 0 { 0 } else { k0 + 1 };
        if self.walks.first().is_some_and(|w| w.next_epoch() != first) {
            // A later wave without kept segments starts again from epoch 0.
            assert_eq!(k0, 0, "the filters' walk is at another epoch");
            self.restart(wave == 0)?;
        }
        let analytic = self.analytic && wave == 0;
        let recording = self.records;
        let every = self.record_every;
        let steps = self.grid.steps();
        let checkpoints = &self.checkpoints;
        let wants_last = |k: usize| {
            analytic
                && ((recording && every > 0 && (k.is_multiple_of(every) || k == steps))
                    || checkpoints.binary_search(&k).is_ok())
        };
        let mut designs = Vec::with_capacity(self.walks.len());
        let mut gains: Vec<Vec<(usize, Vec<f64>)>> = Vec::with_capacity(self.walks.len());
        for (f, walk) in self.walks.iter_mut().enumerate() {
            let d = &self.designs[f];
            let mut c = Collector {
                md: d.m_d(),
                phi: Vec::new(),
                input: None,
                gains: Vec::new(),
                wants: &wants_last,
                moments: Vec::new(),
            };
            walk.advance_on(k1, Some(exact), &mut c)?;
            let constant = match &d.dynamics {
                DesignDynamics::Discrete { .. } => true,
                DesignDynamics::Continuous(_) => false,
            };
            {
                let mut q = records
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                for m in c.moments {
                    if checkpoints.binary_search(&m.step).is_ok() {
                        self.kept[f].push(m.clone());
                    }
                    q.push_back((f, m));
                }
            }
            designs.push(DesignSteps {
                phi: c.phi,
                input: c.input,
                constant,
            });
            gains.push(c.gains);
        }
        // The records in step order across filters.
        {
            let mut q = records
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            q.make_contiguous().sort_by_key(|(f, m)| (m.step, *f));
        }
        // The estimates are advanced (anchored) where they are measured or their moments
        // recorded — epochs of the scenario alone, not of the run's checkpoints or kept runs,
        // so that a replay anchors them where the ensemble did. A checkpoint in between sees
        // them from the last anchor.
        let meas = self.measurement_every;
        let anchor = |k: usize| {
            k == steps
                || (every > 0 && k.is_multiple_of(every))
                || (meas > 0 && k.is_multiple_of(meas))
        };
        let mut aug = augment_segment(
            spare,
            seg,
            &self.layout,
            &designs,
            &mut self.composed,
            &anchor,
        );
        // Per epoch, every filter with channels in order; the kernel's correction is
        // x̂ ← x̂ − G ν, so G = −K.
        let mut epochs: Vec<usize> = Vec::new();
        let mut flat = Vec::new();
        let with: Vec<&Vec<(usize, Vec<f64>)>> = gains.iter().filter(|g| !g.is_empty()).collect();
        if let Some(first) = with.first() {
            for (e, (k, _)) in first.iter().enumerate() {
                epochs.push(*k);
                for g in &with {
                    assert_eq!(g[e].0, *k, "the filters update at the same epochs");
                    flat.extend(g[e].1.iter().map(|v| -v));
                }
            }
        }
        aug.set_gains(&epochs, flat);
        Ok(aug)
    }

    /// What the analytic walks kept, per filter.
    pub fn finish(self) -> Vec<FilterAnalytic> {
        let done = match self.analytic_done {
            Some(d) => d,
            None => self
                .walks
                .iter()
                .map(|w| (w.crossed().to_vec(), w.summary().max_sigma_ratio))
                .collect(),
        };
        done.into_iter()
            .zip(self.kept)
            .map(|((crossed, max_sigma_ratio), checkpoints)| FilterAnalytic {
                checkpoints,
                crossed,
                max_sigma_ratio,
            })
            .collect()
    }
}

/// Where the filters' results go besides the truth's (every method defaults to nothing).
pub trait FilterTarget: EnsembleSink {
    /// Filter `f`'s error moments at a recorded epoch.
    ///
    /// # Errors
    /// The target's own (I/O) errors.
    fn filter_error(&mut self, _f: usize, _m: &Moments) -> Result<(), Error> {
        Ok(())
    }
    /// Filter `f`'s innovation moments at a recorded measurement epoch.
    ///
    /// # Errors
    /// As [`filter_error`](Self::filter_error).
    fn filter_innovation(&mut self, _f: usize, _m: &Moments) -> Result<(), Error> {
        Ok(())
    }
    /// Kept run `run`'s error e = T x − x̂ of filter `f` at epoch `step`, with the run's truth
    /// state x there.
    ///
    /// # Errors
    /// As [`filter_error`](Self::filter_error).
    fn filter_run(
        &mut self,
        _f: usize,
        _run: u64,
        _step: usize,
        _x: &[f64],
        _e: &[f64],
    ) -> Result<(), Error> {
        Ok(())
    }
}

/// An in-memory run keeps the truth's results only.
impl FilterTarget for crate::engine::Collect {}

/// Moments of the rows `r` of `m`.
pub fn sub_moments(m: &Moments, r: std::ops::Range<usize>) -> Moments {
    let d = m.dim();
    Moments {
        step: m.step,
        runs: m.runs,
        mean: m.mean[r.clone()].to_vec(),
        cov: r
            .clone()
            .flat_map(|i| r.clone().map(move |j| m.cov[i * d + j]))
            .collect(),
    }
}

/// The sink of an augmented run: the truth's part to `inner` as a run without filters would
/// give it, each filter's part to its [`FilterTarget`] methods; the error moments at the
/// checkpoints and the innovation moments at checkpoints that are measurement epochs are kept.
pub struct SplitSink<'a> {
    /// The truth's sink and the filters' target.
    pub inner: &'a mut dyn FilterTarget,
    /// The augmented layout.
    pub layout: &'a Layout,
    /// The acceptance checkpoints (sorted).
    pub checkpoints: &'a [usize],
    /// Per filter, its error moments at the checkpoints.
    pub errors: Vec<Vec<Moments>>,
    /// Per filter, its innovation moments at the checkpoints that are measurement epochs.
    pub innovations: Vec<Vec<Moments>>,
}

impl<'a> SplitSink<'a> {
    /// A split sink in front of `inner`.
    pub fn new(
        inner: &'a mut dyn FilterTarget,
        layout: &'a Layout,
        checkpoints: &'a [usize],
    ) -> Self {
        let f = layout.filters.len();
        SplitSink {
            inner,
            layout,
            checkpoints,
            errors: vec![Vec::new(); f],
            innovations: vec![Vec::new(); f],
        }
    }
}

impl EnsembleSink for SplitSink<'_> {
    fn segment_started(&mut self, k0: usize, k1: usize, wave: usize) -> Result<(), Error> {
        self.inner.segment_started(k0, k1, wave)
    }
    fn segment_done(&mut self, k0: usize, k1: usize, wave: usize) -> Result<(), Error> {
        self.inner.segment_done(k0, k1, wave)
    }
    fn epoch(&mut self, m: &Moments) -> Result<(), Error> {
        self.inner.epoch(&sub_moments(m, 0..self.layout.n))?;
        let at_checkpoint = self.checkpoints.binary_search(&m.step).is_ok();
        for (f, s) in self.layout.filters.iter().enumerate() {
            let e = sub_moments(m, s.state.clone());
            self.inner.filter_error(f, &e)?;
            if at_checkpoint {
                self.errors[f].push(e);
            }
        }
        Ok(())
    }
    fn measurement(&mut self, m: &Moments) -> Result<(), Error> {
        self.inner.measurement(&sub_moments(m, 0..self.layout.m))?;
        let at_checkpoint = self.checkpoints.binary_search(&m.step).is_ok();
        for (f, s) in self.layout.filters.iter().enumerate() {
            if s.innovation.is_empty() {
                continue;
            }
            let nu = sub_moments(m, s.innovation.clone());
            self.inner.filter_innovation(f, &nu)?;
            if at_checkpoint {
                self.innovations[f].push(nu);
            }
        }
        Ok(())
    }
    fn block_segment(&mut self, _part: &BlockSegment<'_>) -> Result<(), Error> {
        Ok(())
    }
    fn block_totals(&mut self, _totals: &BlockTotals<'_>) -> Result<(), Error> {
        Ok(())
    }
    fn kept(&mut self, run: u64, step: usize, x: &[f64], y: Option<&[f64]>) -> Result<(), Error> {
        let (n, m) = (self.layout.n, self.layout.m);
        self.inner.kept(run, step, &x[..n], y.map(|y| &y[..m]))?;
        for (f, s) in self.layout.filters.iter().enumerate() {
            self.inner
                .filter_run(f, run, step, &x[..n], &x[s.state.clone()])?;
        }
        Ok(())
    }
}

/// The stacked moments and the sample of the rows `r` of each block of `dim` (one block per
/// checkpoint).
fn split_stack(
    joint: &StackedMoments,
    sample: &CheckpointSample,
    dim: usize,
    r: std::ops::Range<usize>,
) -> (StackedMoments, CheckpointSample) {
    let c = joint.steps.len();
    let rows: Vec<usize> = (0..c)
        .flat_map(|b| r.clone().map(move |i| b * dim + i))
        .collect();
    let d = c * dim;
    let stacked = if joint.mean.len() == d {
        StackedMoments {
            steps: joint.steps.clone(),
            runs: joint.runs,
            mean: rows.iter().map(|&i| joint.mean[i]).collect(),
            cov: rows
                .iter()
                .flat_map(|&i| rows.iter().map(move |&j| joint.cov[i * d + j]))
                .collect(),
        }
    } else {
        StackedMoments {
            steps: joint.steps.clone(),
            runs: joint.runs,
            mean: Vec::new(),
            cov: Vec::new(),
        }
    };
    let per_run = sample.states.len().checked_div(sample.runs).unwrap_or(0);
    let states = if per_run == 0 {
        Vec::new()
    } else {
        let cs = per_run / dim;
        sample
            .states
            .chunks_exact(per_run)
            .flat_map(|run| {
                (0..cs).flat_map(move |b| run[b * dim + r.start..b * dim + r.end].iter().copied())
            })
            .collect()
    };
    (
        stacked,
        CheckpointSample {
            runs: sample.runs,
            states,
        },
    )
}

/// Cuts an augmented result into the truth's (in place: its joint stack and sample become the
/// truth's) and returns each filter's joint stack and sample.
pub fn split_result(
    r: &mut EnsembleResult,
    layout: &Layout,
) -> Vec<(StackedMoments, CheckpointSample)> {
    let dim = layout.n_aug();
    let filters = layout
        .filters
        .iter()
        .map(|s| split_stack(&r.joint, &r.sample, dim, s.state.clone()))
        .collect();
    let (joint, sample) = split_stack(&r.joint, &r.sample, dim, 0..layout.n);
    r.joint = joint;
    r.sample = sample;
    filters
}
