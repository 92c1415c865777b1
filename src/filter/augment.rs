//! The design filters inside the simulator: the truth and every filter's estimate simulated
//! together as one augmented state [x; x̂_1; …; x̂_F], recorded as [x; e_1; …; e_F]
//! (`docs/filters.md` §4).
//!
//! Owns the [`Layout`] of the augmented state and measurement vectors, the kernel form of the
//! augmented model ([`engine_model`]: its initial state, its measurement rows — y, then each
//! filter's innovation ν_f —, the corrections x̂_f ← x̂_f + K_f ν_f and the recorded map
//! e_f = T_f x − x̂_f) and the augmented steps ([`augment_segment`]). It draws nothing: the
//! augmented model consumes exactly the normals of the truth (one per nonzero column of L0,
//! L_k and L_R), so the truth's runs are the runs without filters, and a filter's estimate is
//! that of a Kalman filter run on each run's own y.
//!
//! # Algorithm
//! Per run, with the gains K_k shared by every run (`analysis`):
//! * start: x_0 = μ0 + L0 z, x̂_0 = x̂0 (the filter's initial estimate: no draw);
//! * predict: x_{k+1} = Φ_k x_k + L_k z_k + Γ_k u_k, x̂_{k+1} = Φ̂_k x̂_k + Γ̂_k û_k — the
//!   estimate is noise-free and moves on its own between measurements, so the kernel advances
//!   it only at anchor epochs (a measurement, recorded moments) by the steps composed since
//!   the last one ([`Composed`]), and sees it from there where a checkpoint or a kept run is
//!   recorded in between;
//! * at a measurement epoch, on the same measurement normals v as y:
//!   ν = y_c − Ĥ x̂⁻ = H_c x + (L_R v)_c − Ĥ x̂⁻, then x̂ = x̂⁻ + K ν (the Joseph form is the
//!   covariance's; the state update is the same for any form);
//! * recorded: e = T x − x̂ (moments, checkpoints, kept runs).

use std::ops::Range;

use faer::Mat;

use super::design::FilterDesign;
use crate::discrete::Segment;
use crate::engine::kernel::PackedSegment;
use crate::engine::{Correction, EngineModel, RidingSteps};
use crate::linalg::cholesky_semidefinite;
use crate::model::LinearModel;

/// One filter's place in the augmented vectors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Slot {
    /// The filter's name.
    pub name: String,
    /// Its error e_f: these rows of the augmented state.
    pub state: Range<usize>,
    /// Its innovation ν_f: these rows of the augmented measurement (empty without channels).
    pub innovation: Range<usize>,
}

impl Slot {
    /// Design states m_d.
    pub fn m_d(&self) -> usize {
        self.state.len()
    }
}

/// Where the truth and each filter sit in the augmented state and measurement vectors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// Truth states n (rows 0..n of the state).
    pub n: usize,
    /// Truth measurement channels m (rows 0..m of the measurement).
    pub m: usize,
    /// The filters, in scenario order.
    pub filters: Vec<Slot>,
}

impl Layout {
    /// The layout of `designs` against a truth of n states and m channels.
    pub fn of(n: usize, m: usize, designs: &[FilterDesign]) -> Layout {
        let (mut xs, mut ys) = (n, m);
        let filters = designs
            .iter()
            .map(|d| {
                let slot = Slot {
                    name: d.name.clone(),
                    state: xs..xs + d.m_d(),
                    innovation: ys..ys + d.channels.len(),
                };
                xs += d.m_d();
                ys += d.channels.len();
                slot
            })
            .collect();
        Layout { n, m, filters }
    }

    /// Rows of the augmented state.
    pub fn n_aug(&self) -> usize {
        self.filters.last().map_or(self.n, |s| s.state.end)
    }

    /// Rows of the augmented measurement.
    pub fn m_aug(&self) -> usize {
        self.filters.last().map_or(self.m, |s| s.innovation.end)
    }
}

/// The kernel form of `truth` with `designs` riding along (see the module header).
pub fn engine_model(truth: &LinearModel, designs: &[FilterDesign]) -> (EngineModel, Layout) {
    let (n, m) = (truth.n(), truth.m());
    let layout = Layout::of(n, m, designs);
    let (na, ma) = (layout.n_aug(), layout.m_aug());
    let l0 = cholesky_semidefinite(truth.p0());
    let mut x0 = truth.x0_mean().to_vec();
    let mut p0 = Mat::<f64>::zeros(na, na);
    for i in 0..n {
        for j in 0..n {
            p0[(i, j)] = l0[(i, j)];
        }
    }
    // Recorded: x itself, then e_f = T_f x − x̂_f.
    let mut recorded = Mat::<f64>::zeros(na, na);
    for i in 0..n {
        recorded[(i, i)] = 1.0;
    }
    for (d, s) in designs.iter().zip(&layout.filters) {
        x0.extend_from_slice(d.x0_mean());
        for (a, r) in s.state.clone().enumerate() {
            for j in 0..n {
                recorded[(r, j)] = d.t[(a, j)];
            }
            recorded[(r, r)] = -1.0;
        }
    }
    let measurement = match (truth.h(), truth.r()) {
        (Some(h), Some(r)) => {
            let lr = cholesky_semidefinite(r);
            let mut ha = Mat::<f64>::zeros(ma, na);
            let mut la = Mat::<f64>::zeros(ma, ma);
            for i in 0..m {
                for j in 0..n {
                    ha[(i, j)] = h[(i, j)];
                }
                for j in 0..m {
                    la[(i, j)] = lr[(i, j)];
                }
            }
            for (d, s) in designs.iter().zip(&layout.filters) {
                for (c, row) in s.innovation.clone().enumerate() {
                    let ch = d.channels[c];
                    // ν = H_c x + (L_R v)_c − Ĥ x̂.
                    for j in 0..n {
                        ha[(row, j)] = h[(ch, j)];
                    }
                    for (a, col) in s.state.clone().enumerate() {
                        ha[(row, col)] = -d.h[(c, a)];
                    }
                    for j in 0..m {
                        la[(row, j)] = lr[(ch, j)];
                    }
                }
            }
            Some((ha, la))
        }
        _ => None,
    };
    let corrections = layout
        .filters
        .iter()
        .filter(|s| !s.innovation.is_empty())
        .map(|s| Correction {
            rows: s.state.clone(),
            from: s.innovation.clone(),
        })
        .collect();
    (
        EngineModel {
            n: na,
            x0_mean: x0,
            p0_factor: p0,
            measurement,
            corrections,
            // Only the truth's and each filter's own error moments are asked for.
            moment_blocks: Some(
                (0..layout.n_aug())
                    .map(|i| {
                        layout
                            .filters
                            .iter()
                            .find(|s| s.state.contains(&i))
                            .map_or(0, |s| s.state.start)
                    })
                    .collect(),
            ),
            recorded: Some(recorded),
        },
        layout,
    )
}

/// One design's steps over a segment: Φ̂_k (m_d × m_d, row-major) and Γ̂_k û_k per step, or
/// one Φ̂ for every step when the design is time-invariant without an input.
#[derive(Debug, Clone, Default)]
pub struct DesignSteps {
    /// Φ̂ of each step (m_d² each), or of the one step.
    pub phi: Vec<f64>,
    /// Γ̂ û of each step (m_d each), when the design has a known input.
    pub input: Option<Vec<f64>>,
    /// True when `phi` holds one step for all.
    pub constant: bool,
}

/// The estimates' steps composed since their last anchor epoch, carried from one segment to
/// the next: per filter Ψ = Φ̂_{k−1} ⋯ Φ̂_j and c = Σ_i Φ̂_{k−1} ⋯ Φ̂_{i+1} Γ̂_i û_i, so that
/// x̂_k = Ψ x̂_j + c between measurements (the kernel advances x̂ only at anchors: the epochs
/// with a measurement or recorded moments, and sees it from the last one where a checkpoint or
/// a kept run is recorded in between).
#[derive(Debug, Clone)]
pub struct Composed {
    psi: Vec<Vec<f64>>,
    c: Vec<Vec<f64>>,
    /// At an anchor: Ψ = I, c = 0 (the next step's map is its own).
    fresh: bool,
}

impl Composed {
    /// At epoch 0 (an anchor).
    pub fn start() -> Self {
        Composed {
            psi: Vec::new(),
            c: Vec::new(),
            fresh: true,
        }
    }
}

/// The augmented segment of the truth segment `truth` (the simulated side's) with each
/// design's steps (`designs[f]`, the same k0 … k1) in kernel form: the truth step by step, the
/// estimates x̂_f riding along by their composed steps (`composed`, carried in from the
/// previous segment and out to the next), anchored where `anchor(k)`. `old`: a packed segment
/// whose buffers to reuse.
pub fn augment_segment(
    old: Option<PackedSegment>,
    truth: &Segment,
    layout: &Layout,
    designs: &[DesignSteps],
    composed: &mut Composed,
    anchor: &dyn Fn(usize) -> bool,
) -> PackedSegment {
    let dims: Vec<usize> = layout.filters.iter().map(Slot::m_d).collect();
    let total: usize = dims.iter().sum();
    let per: usize = dims.iter().map(|d| d * d).sum();
    let len = truth.len();
    let has_input = designs.iter().any(|d| d.input.is_some());
    if composed.psi.len() != dims.len() {
        composed.psi = dims.iter().map(|d| vec![0.0; d * d]).collect();
        composed.c = dims.iter().map(|d| vec![0.0; *d]).collect();
    }
    let mut jumps = Vec::with_capacity(len * per);
    let mut offsets = has_input.then(|| Vec::with_capacity(len * total));
    let mut anchors = Vec::with_capacity(len);
    let mut next = Vec::new();
    for (i, k) in (truth.k0()..truth.k1()).enumerate() {
        for (f, (d, &md)) in designs.iter().zip(&dims).enumerate() {
            let at = if d.constant { 0 } else { i * md * md };
            let phi = &d.phi[at..at + md * md];
            let g = d.input.as_ref().map(|g| &g[i * md..(i + 1) * md]);
            let (psi, c) = (&mut composed.psi[f], &mut composed.c[f]);
            if composed.fresh {
                psi.copy_from_slice(phi);
                match g {
                    Some(g) => c.copy_from_slice(g),
                    None => c.fill(0.0),
                }
            } else {
                // Ψ ← Φ̂ Ψ, c ← Φ̂ c + Γ̂û.
                next.clear();
                next.resize(md * md, 0.0);
                for a in 0..md {
                    for b in 0..md {
                        let p = phi[a * md + b];
                        if p != 0.0 {
                            for j in 0..md {
                                next[a * md + j] += p * psi[b * md + j];
                            }
                        }
                    }
                }
                psi.copy_from_slice(&next);
                let cn: Vec<f64> = (0..md)
                    .map(|a| {
                        let s: f64 = (0..md).map(|b| phi[a * md + b] * c[b]).sum();
                        s + g.map_or(0.0, |g| g[a])
                    })
                    .collect();
                c.copy_from_slice(&cn);
            }
            jumps.extend_from_slice(psi);
            if let Some(o) = offsets.as_mut() {
                o.extend_from_slice(c);
            }
        }
        let a = anchor(k + 1);
        anchors.push(a);
        composed.fresh = a;
    }
    PackedSegment::refill_riding(
        old,
        truth,
        &RidingSteps {
            blocks: &dims,
            jumps: &jumps,
            offsets: offsets.as_deref(),
            anchors: &anchors,
        },
    )
}
