//! The design filters inside the simulator: the truth and every filter's estimation error
//! simulated together as one augmented state [x; e_1; …; e_F] (`docs/filters.md` §4).
//!
//! Owns the [`Layout`] of the augmented state and measurement vectors, the kernel form of the
//! augmented model ([`engine_model`]: its initial state, its measurement rows — y, then each
//! filter's innovation ν_f — and the corrections e_f ← e_f − K_f ν_f) and the augmented steps
//! ([`augment_segment`]). It draws nothing: the augmented model consumes exactly the normals of
//! the truth (one per nonzero column of L0, L_k and L_R), so the truth's runs are the runs
//! without filters, and a filter's error is that of a Kalman filter run on each run's own y.
//!
//! # Algorithm
//! With e = T x − x̂ (SPEC §1.6, `analysis` for the moments):
//! * start: x_0 = μ0 + L0 z, e_0 = T x_0 − x̂_0, so the factor is [L0; T L0], the mean
//!   [μ0; T μ0 − x̂_0];
//! * predict: e_{k+1} = D_k x_k + Φ̂_k e_k + T L_k z_k + T Γ_k u_k − Γ̂_k û_k, D_k = TΦ_k − Φ̂_k T;
//! * at a measurement epoch, on the same measurement normals v as y:
//!   ν = y_c − Ĥ x̂⁻ = (H_c − Ĥ T) x + Ĥ e⁻ + (L_R v)_c, then e = e⁻ − K ν (the Joseph form is
//!   the covariance's; the state update is the same for any form).

use std::ops::Range;

use faer::Mat;

use super::design::FilterDesign;
use crate::discrete::{Segment, StepData};
use crate::engine::{Correction, EngineModel};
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
    let mu0 = truth.x0_mean();
    let mut x0 = mu0.to_vec();
    let mut p0 = Mat::<f64>::zeros(na, na);
    for i in 0..n {
        for j in 0..n {
            p0[(i, j)] = l0[(i, j)];
        }
    }
    for (d, s) in designs.iter().zip(&layout.filters) {
        let t = &d.t;
        for (a, r) in s.state.clone().enumerate() {
            x0.push(dot_row(t, a, mu0) - d.x0_mean()[a]);
            for j in 0..n {
                p0[(r, j)] = (0..n).map(|l| t[(a, l)] * l0[(l, j)]).sum();
            }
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
                    // (H_c − Ĥ T) over the truth, Ĥ over e_f.
                    for j in 0..n {
                        let ht: f64 = (0..d.m_d()).map(|a| d.h[(c, a)] * d.t[(a, j)]).sum();
                        ha[(row, j)] = h[(ch, j)] - ht;
                    }
                    for (a, col) in s.state.clone().enumerate() {
                        ha[(row, col)] = d.h[(c, a)];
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
        },
        layout,
    )
}

fn dot_row(a: &Mat<f64>, i: usize, v: &[f64]) -> f64 {
    (0..a.ncols()).map(|j| a[(i, j)] * v[j]).sum()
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

/// The augmented steps of the truth segment `truth` (the simulated side's) with each design's
/// steps (`designs[f]`, the same k0 … k1).
pub fn augment_segment(
    truth: &Segment,
    layout: &Layout,
    t: &[&Mat<f64>],
    designs: &[DesignSteps],
) -> Segment {
    let (n, na) = (layout.n, layout.n_aug());
    let constant = truth.is_constant() && designs.iter().all(|d| d.constant);
    let step_of = |st: crate::discrete::StepRef<'_>, i: usize| -> StepData {
        let mut phi = vec![0.0; na * na];
        let mut factor = vec![0.0; na * na];
        for r in 0..n {
            phi[r * na..r * na + n].copy_from_slice(&st.phi[r * n..(r + 1) * n]);
            factor[r * na..r * na + n].copy_from_slice(&st.factor[r * n..(r + 1) * n]);
        }
        for ((s, d), tm) in layout.filters.iter().zip(designs).zip(t) {
            let md = s.m_d();
            let ph = if d.constant {
                &d.phi[..md * md]
            } else {
                &d.phi[i * md * md..(i + 1) * md * md]
            };
            for (a, r) in s.state.clone().enumerate() {
                let row = &mut phi[r * na..(r + 1) * na];
                // D = TΦ − Φ̂T.
                for j in 0..n {
                    let tp: f64 = (0..n).map(|l| tm[(a, l)] * st.phi[l * n + j]).sum();
                    let pt: f64 = (0..md).map(|b| ph[a * md + b] * tm[(b, j)]).sum();
                    row[j] = tp - pt;
                }
                row[s.state.start..s.state.end].copy_from_slice(&ph[a * md..(a + 1) * md]);
                let frow = &mut factor[r * na..(r + 1) * na];
                for (j, v) in frow[..n].iter_mut().enumerate() {
                    *v = (0..n).map(|l| tm[(a, l)] * st.factor[l * n + j]).sum();
                }
            }
        }
        StepData {
            phi,
            qd: Vec::new(),
            factor,
        }
    };
    let has_input = truth.inputs().is_some() || designs.iter().any(|d| d.input.is_some());
    let input = has_input.then(|| {
        let mut g = Vec::with_capacity(truth.len() * na);
        for (i, k) in (truth.k0()..truth.k1()).enumerate() {
            let gu = truth.step(k).input;
            for r in 0..n {
                g.push(gu.map_or(0.0, |v| v[r]));
            }
            for ((s, d), tm) in layout.filters.iter().zip(designs).zip(t) {
                let md = s.m_d();
                for a in 0..md {
                    let tg: f64 = gu.map_or(0.0, |v| (0..n).map(|l| tm[(a, l)] * v[l]).sum());
                    let gh = d.input.as_ref().map_or(0.0, |v| v[i * md + a]);
                    g.push(tg - gh);
                }
            }
        }
        g
    });
    if constant {
        let lti = step_of(truth.lti_step().expect("an LTI segment"), 0);
        return Segment::without_qd(
            truth.k0(),
            truth.len(),
            na,
            Some(std::sync::Arc::new(lti)),
            (Vec::new(), Vec::new()),
            input,
        );
    }
    let mut phi = Vec::with_capacity(truth.len() * na * na);
    let mut factor = Vec::with_capacity(truth.len() * na * na);
    for (i, k) in (truth.k0()..truth.k1()).enumerate() {
        let s = step_of(truth.step(k), i);
        phi.extend(s.phi);
        factor.extend(s.factor);
    }
    Segment::without_qd(truth.k0(), truth.len(), na, None, (phi, factor), input)
}
