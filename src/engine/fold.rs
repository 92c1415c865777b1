//! The in-order fold of reduction-block moments into the ensemble's statistics.
//!
//! Owns the one definition of how block results become ensemble results: the epoch moments of
//! the blocks are merged ([`MomentAccumulator::merge_parts`], Chan's update) into one accumulator
//! per recorded epoch, block after block in block order; the blocks' joint checkpoint moments
//! likewise; their checkpoint samples are concatenated in block order up to the sample's bound.
//! The runner folds the blocks it simulates with it; the merge of shard logs
//! ([`crate::shard`]) folds the blocks the shards recorded with it — the same code over the same
//! numbers in the same order, which is why a merged ensemble is bit-identical to the
//! single-machine one (`docs/distributed.md`). Chan's update is not associative in floating
//! point: only a left fold over blocks in order reproduces the bits, never a merge of merges.

use super::stats::{CheckpointSample, MomentAccumulator};
use crate::error::Error;
use crate::moments::{Moments, StackedMoments};

/// One reduction block's moments over one time segment: what the runner merges, and what a
/// shard log records for an exact merge.
#[derive(Debug, Clone, Copy)]
pub struct BlockSegment<'a> {
    /// The reduction block (runs 256·block …).
    pub block: usize,
    /// Its runs.
    pub runs: u64,
    /// The recorded epochs of the segment, ascending.
    pub epochs: &'a [usize],
    /// `epochs.len()` × n means.
    pub mean: &'a [f64],
    /// `epochs.len()` × n(n+1)/2 packed scatter matrices (lower triangle, row by row).
    pub m2: &'a [f64],
    /// The recorded measurement epochs of the segment, ascending (empty without H).
    pub meas_epochs: &'a [usize],
    /// `meas_epochs.len()` × m means.
    pub meas_mean: &'a [f64],
    /// `meas_epochs.len()` × m(m+1)/2 packed scatter matrices.
    pub meas_m2: &'a [f64],
}

/// One reduction block's totals after its last segment: its joint checkpoint moments and its
/// part of the checkpoint sample.
#[derive(Debug, Clone, Copy)]
pub struct BlockTotals<'a> {
    /// The reduction block.
    pub block: usize,
    /// Its runs.
    pub runs: u64,
    /// The checkpoints it reached (all of them unless the run was stopped).
    pub checkpoints: usize,
    /// Moments of the stacked states [x(k_1); …; x(k_c)]: c·n means (empty without
    /// checkpoints).
    pub joint_mean: &'a [f64],
    /// Their packed scatter, (c·n)(c·n + 1)/2 values.
    pub joint_m2: &'a [f64],
    /// Runs of the block in the checkpoint sample (its first ones).
    pub sample_runs: usize,
    /// `[run][checkpoint][state]`, `sample_runs`·c·n values.
    pub sample: &'a [f64],
}

/// One accumulator per recorded epoch (a segment's epochs, or all of them), in step order.
#[derive(Debug, Clone)]
pub struct EpochAccumulators {
    epochs: Vec<usize>,
    dim: usize,
    acc: Vec<MomentAccumulator>,
}

impl EpochAccumulators {
    /// Empty accumulators of `dim`-vectors at `epochs` (ascending).
    pub fn new(epochs: Vec<usize>, dim: usize) -> Self {
        let acc = (0..epochs.len())
            .map(|_| MomentAccumulator::new(dim))
            .collect();
        EpochAccumulators { epochs, dim, acc }
    }

    /// The epochs, ascending.
    pub fn epochs(&self) -> &[usize] {
        &self.epochs
    }

    /// Where `epoch` is among the epochs, if it is one.
    pub fn position(&self, epoch: usize) -> Option<usize> {
        self.epochs.binary_search(&epoch).ok()
    }

    /// Merges one block's moments at the epochs `epochs[offset..]` (as many as `mean` holds).
    pub fn merge(&mut self, offset: usize, runs: u64, mean: &[f64], m2: &[f64]) {
        let dim = self.dim;
        let dp = dim * (dim + 1) / 2;
        for (e, acc) in self.acc[offset..]
            .iter_mut()
            .enumerate()
            .take(mean.len() / dim.max(1))
        {
            acc.merge_parts(
                runs,
                &mean[e * dim..(e + 1) * dim],
                &m2[e * dp..(e + 1) * dp],
            );
        }
    }

    /// Hands every epoch's moments at or before `through` to `emit`, in step order (epochs no
    /// block reached are skipped).
    ///
    /// # Errors
    /// The first error of `emit`.
    pub fn emit(
        &self,
        through: usize,
        emit: &mut dyn FnMut(&Moments) -> Result<(), Error>,
    ) -> Result<(), Error> {
        for (&k, a) in self.epochs.iter().zip(&self.acc) {
            if k <= through && a.count() > 0 {
                emit(&a.moments_at(k))?;
            }
        }
        Ok(())
    }
}

/// The fold of the blocks' totals: the joint checkpoint moments, the checkpoint sample and the
/// run count.
#[derive(Debug, Clone)]
pub struct TotalsFold {
    n: usize,
    joint: MomentAccumulator,
    sample: Vec<f64>,
    sample_runs: usize,
    sample_cap: usize,
    runs: u64,
}

impl TotalsFold {
    /// For an n-state model with `checkpoints` checkpoints and a sample of at most `sample_cap`
    /// runs.
    pub fn new(n: usize, checkpoints: usize, sample_cap: usize) -> Self {
        TotalsFold {
            n,
            joint: MomentAccumulator::new(checkpoints * n),
            sample: Vec::new(),
            sample_runs: 0,
            sample_cap,
            runs: 0,
        }
    }

    /// Adds the next block in block order (its sample runs beyond the cap are left out).
    pub fn add(&mut self, t: &BlockTotals<'_>) {
        if self.joint.dim() > 0 && !t.joint_mean.is_empty() {
            self.joint.merge_parts(t.runs, t.joint_mean, t.joint_m2);
        }
        let take = t
            .sample_runs
            .min(self.sample_cap - self.sample_runs.min(self.sample_cap));
        let per_run = t.checkpoints * self.n;
        self.sample.extend_from_slice(&t.sample[..take * per_run]);
        self.sample_runs += take;
        self.runs += t.runs;
    }

    /// Runs folded so far.
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// The joint moments over the first `steps.len()` checkpoints (`steps` are their steps)
    /// and the sample.
    pub fn finish(self, steps: &[usize]) -> (StackedMoments, CheckpointSample) {
        let done = self.runs > 0;
        let cn = steps.len() * self.n;
        let joint = StackedMoments {
            steps: steps.to_vec(),
            runs: self.joint.count(),
            mean: if done && cn > 0 {
                self.joint.mean()[..cn].to_vec()
            } else {
                Vec::new()
            },
            cov: if done && cn > 0 {
                let full = self.joint.covariance();
                let d = self.joint.dim();
                (0..cn)
                    .flat_map(|i| full[i * d..i * d + cn].iter().copied())
                    .collect()
            } else {
                Vec::new()
            },
        };
        let sample = CheckpointSample {
            runs: self.sample_runs,
            states: self.sample,
        };
        (joint, sample)
    }
}
