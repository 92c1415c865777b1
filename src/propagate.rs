//! Analytic mean and covariance of a discretized model (docs/models.md §7, Farrell 4.97–4.100).
//!
//! Owns three deterministic routes to the moments, which the acceptance tests and the
//! cross-checks hold against each other:
//! - the **discrete recursion** μ_{k+1} = Φ_k μ_k + Γ_k u_k, P_{k+1} = Φ_k P_k Φ_kᵀ + Qd_k on the
//!   *same* Φ_k, Qd_k the simulator uses ([`propagate`], [`Propagator`]), plus the cross-epoch
//!   covariance Φ(k_j, k_i) P_{k_i} ([`transition`], [`cross_covariance`], and all pairs of a
//!   set of steps in one walk, [`joint_cross_covariances`]);
//! - the **continuous route** Ṗ = F P + P Fᵀ + G Q Gᵀ, μ̇ = F μ + B u integrated by an adaptive
//!   Dormand–Prince 5(4) method with F(t), u(t) evaluated continuously ([`continuous_moments`]);
//! - the **steady state** of a stable LTI model, F P + P Fᵀ + G Q Gᵀ = 0 ([`steady_state`]).
//!
//! No sampling, no threads, no I/O.

use std::collections::BTreeMap;

use faer::{Mat, MatRef};

use crate::discrete::{DiscreteModel, Segment, StepData, StepRef};
use crate::error::NumericalError;
use crate::linalg::Dense;
use crate::model::{LinearModel, TimeGrid};

/// The callback of an analytic walk: `emit(k, μ_k, P_k)` at each recorded epoch.
pub type MomentVisitor<'a> = dyn FnMut(usize, &[f64], &[f64]) + 'a;

/// Mean and covariance at the epochs t_0 = 0, …, t_K.
#[derive(Debug, Clone)]
pub struct Analytic {
    /// Epoch times (s).
    pub times: Vec<f64>,
    /// μ at each epoch (length n each).
    pub mean: Vec<Vec<f64>>,
    /// P at each epoch (n × n, exactly symmetric).
    pub cov: Vec<Mat<f64>>,
}

// ------------------------------------------------------------------------------------------------
// Discrete route
// ------------------------------------------------------------------------------------------------

/// The discrete recursion one epoch at a time, without storing the history (for long runs that
/// record only some epochs).
///
/// # Algorithm
/// μ ← Φ_k μ + Γ_k u_k; P ← Φ_k P Φ_kᵀ + Qd_k, then P ← (P + Pᵀ)/2.
///
/// # Correctness
/// Both terms are congruences of / sums of PSD matrices, so P stays PSD up to rounding over any
/// horizon; the symmetrization keeps it exactly symmetric. Structural zeros stay exact without
/// any masking: Φ_k and Qd_k carry exact zeros outside their reachability patterns (see
/// [`crate::discrete::Structure`]), every product with an exact zero is an exact zero, and so
/// P_k is exactly zero outside reach·pattern(P0)·reachᵀ ∪ pattern(Qd).
#[derive(Debug, Clone)]
pub struct Propagator<'a> {
    dm: &'a DiscreteModel,
    k: usize,
    mean: Vec<f64>,
    cov: Dense,
    phi: Dense,
    qd: Dense,
    /// Step index whose Φ, Qd are loaded in `phi`, `qd`.
    loaded: Option<usize>,
    /// Scratch of `advance` (the next mean, Φ P, the next P), so a step allocates nothing.
    next_mean: Vec<f64>,
    phi_p: Dense,
    next_cov: Dense,
}

impl<'a> Propagator<'a> {
    /// Starts at epoch 0 with μ0, P0 (P0 is symmetrized).
    pub fn new(dm: &'a DiscreteModel, x0_mean: &[f64], p0: MatRef<'_, f64>) -> Self {
        let n = dm.n();
        assert_eq!(x0_mean.len(), n, "x0_mean has the wrong length");
        assert!(p0.nrows() == n && p0.ncols() == n, "P0 has the wrong shape");
        let mut cov = Dense::from_mat(p0);
        cov.symmetrize();
        Propagator {
            dm,
            k: 0,
            mean: x0_mean.to_vec(),
            cov,
            phi: Dense::zeros(n, n),
            qd: Dense::zeros(n, n),
            loaded: None,
            next_mean: vec![0.0; n],
            phi_p: Dense::zeros(n, n),
            next_cov: Dense::zeros(n, n),
        }
    }

    /// The current epoch k.
    pub fn epoch(&self) -> usize {
        self.k
    }

    /// μ_k.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// P_k.
    pub fn cov(&self) -> Mat<f64> {
        self.cov.to_mat()
    }

    /// Advances to epoch k + 1; returns false (and does nothing) at the last epoch.
    pub fn advance(&mut self) -> bool {
        let k = self.k;
        if k >= self.dm.n_steps() {
            return false;
        }
        let idx = if self.dm.is_constant() { 0 } else { k };
        if self.loaded != Some(idx) {
            let s = self.dm.step(k);
            self.phi.copy_from_mat(s.phi.as_ref());
            self.qd.copy_from_mat(s.qd.as_ref());
            self.loaded = Some(idx);
        }
        let n = self.dm.n();
        for (i, v) in self.next_mean.iter_mut().enumerate() {
            let row = &self.phi.data()[i * n..(i + 1) * n];
            *v = row.iter().zip(&self.mean).map(|(a, b)| a * b).sum();
        }
        if let Some(g) = self.dm.input(k) {
            for (v, gi) in self.next_mean.iter_mut().zip(g) {
                *v += gi;
            }
        }
        std::mem::swap(&mut self.mean, &mut self.next_mean);
        Dense::sandwich_into(&mut self.next_cov, &mut self.phi_p, &self.phi, &self.cov);
        self.next_cov.axpy(1.0, &self.qd);
        self.next_cov.symmetrize();
        std::mem::swap(&mut self.cov, &mut self.next_cov);
        self.k += 1;
        true
    }
}

/// The discrete recursion from μ0, P0 over every epoch of `grid`.
pub fn propagate_from(
    dm: &DiscreteModel,
    grid: &TimeGrid,
    x0_mean: &[f64],
    p0: MatRef<'_, f64>,
) -> Analytic {
    assert_eq!(
        dm.n_steps(),
        grid.steps(),
        "grid and discrete model disagree"
    );
    let mut prop = Propagator::new(dm, x0_mean, p0);
    let k_max = dm.n_steps();
    let mut out = Analytic {
        times: Vec::with_capacity(k_max + 1),
        mean: Vec::with_capacity(k_max + 1),
        cov: Vec::with_capacity(k_max + 1),
    };
    loop {
        out.times.push(grid.time(prop.epoch()));
        out.mean.push(prop.mean().to_vec());
        out.cov.push(prop.cov());
        if !prop.advance() {
            break;
        }
    }
    out
}

/// The discrete recursion from the model's μ0, P0.
pub fn propagate(model: &LinearModel, grid: &TimeGrid, dm: &DiscreteModel) -> Analytic {
    propagate_from(dm, grid, model.x0_mean(), model.p0().as_ref())
}

/// The state-transition matrix Φ(t_to, t_from) = Φ_{to−1} ⋯ Φ_{from} (identity when equal).
pub fn transition(dm: &DiscreteModel, from: usize, to: usize) -> Mat<f64> {
    assert!(
        from <= to && to <= dm.n_steps(),
        "transition needs from ≤ to ≤ K"
    );
    let n = dm.n();
    let mut acc = Dense::identity(n);
    let mut tmp = Dense::zeros(n, n);
    let mut phi = Dense::zeros(n, n);
    for k in from..to {
        phi.copy_from_mat(dm.step(k).phi.as_ref());
        Dense::matmul_into(&mut tmp, &phi, &acc);
        std::mem::swap(&mut acc, &mut tmp);
    }
    acc.to_mat()
}

/// The blocks Φ(t_b, t_a) P_a of the joint-in-time covariance for every pair a ≤ b of `steps`
/// (see [`joint_cross_covariances`]).
#[derive(Debug, Clone)]
pub struct CrossCovariances {
    /// The distinct steps, increasing.
    steps: Vec<usize>,
    /// blocks[i·m + j] = Φ(steps[j], steps[i]) P_{steps[i]} for i ≤ j (m = steps.len()).
    blocks: Vec<Option<Mat<f64>>>,
}

impl CrossCovariances {
    /// Cov(x_to, x_from) = Φ(t_to, t_from) P_from for two of the steps with from ≤ to.
    pub fn get(&self, from: usize, to: usize) -> &Mat<f64> {
        let m = self.steps.len();
        let pos = |k: usize| {
            self.steps
                .binary_search(&k)
                .expect("step is not one of the joint steps")
        };
        let (i, j) = (pos(from), pos(to));
        assert!(i <= j, "CrossCovariances::get needs from ≤ to");
        self.blocks[i * m + j].as_ref().unwrap()
    }
}

/// [`cross_covariance`] for every pair from ≤ to of `steps` (any order, repeats allowed), with
/// `p(k)` = P_k, in one walk over the steps from the smallest to the largest.
///
/// # Algorithm
/// Along the walk, one running product Φ(k, k_i) per step k_i already passed is kept and
/// multiplied on the left by Φ_k at every step, exactly as [`transition`] builds it; when the
/// walk reaches a step k_j, Φ(k_j, k_i) P_{k_i} is taken for every earlier k_i. Each block is
/// therefore bit for bit the [`cross_covariance`] of the pair, at one walk in total instead of
/// one per pair.
pub fn joint_cross_covariances<'p>(
    dm: &DiscreteModel,
    steps: &[usize],
    p: impl Fn(usize) -> MatRef<'p, f64>,
) -> CrossCovariances {
    let mut uniq = steps.to_vec();
    uniq.sort_unstable();
    uniq.dedup();
    assert!(
        uniq.last().is_none_or(|&k| k <= dm.n_steps()),
        "joint steps must be ≤ K"
    );
    let n = dm.n();
    let m = uniq.len();
    let mut blocks: Vec<Option<Mat<f64>>> = vec![None; m * m];
    let block = |acc: &Dense, k: usize| Dense::matmul(acc, &Dense::from_mat(p(k))).to_mat();
    // acc[i] = Φ(k, uniq[i]) for the steps uniq[i] ≤ k passed so far.
    let mut acc: Vec<Dense> = Vec::with_capacity(m);
    let mut tmp = Dense::zeros(n, n);
    let mut phi = Dense::zeros(n, n);
    let mut next = 0;
    let first = uniq.first().copied().unwrap_or(0);
    let last = uniq.last().copied().unwrap_or(0);
    for k in first..=last {
        // Reached step k: close the blocks ending here, then start the product from here.
        if next < m && uniq[next] == k {
            let j = next;
            for (i, a) in acc.iter().enumerate() {
                blocks[i * m + j] = Some(block(a, uniq[i]));
            }
            let id = Dense::identity(n);
            blocks[j * m + j] = Some(block(&id, k));
            acc.push(id);
            next += 1;
        }
        if k == last {
            break;
        }
        phi.copy_from_mat(dm.step(k).phi.as_ref());
        for a in acc.iter_mut() {
            Dense::matmul_into(&mut tmp, &phi, a);
            std::mem::swap(a, &mut tmp);
        }
    }
    CrossCovariances {
        steps: uniq,
        blocks,
    }
}

/// Cov(x_to, x_from) = E[(x_to − μ_to)(x_from − μ_from)ᵀ] = Φ(t_to, t_from) P_from, the
/// off-diagonal block of the joint-in-time covariance (docs/statistics.md).
pub fn cross_covariance(
    dm: &DiscreteModel,
    p_from: MatRef<'_, f64>,
    from: usize,
    to: usize,
) -> Mat<f64> {
    let phi = Dense::from_mat(transition(dm, from, to).as_ref());
    Dense::matmul(&phi, &Dense::from_mat(p_from)).to_mat()
}

// ------------------------------------------------------------------------------------------------
// Continuous route: adaptive Dormand–Prince 5(4)
// ------------------------------------------------------------------------------------------------

/// Error control of [`continuous_moments`].
///
/// A step is accepted when every component's local error estimate e satisfies
/// |e| ≤ atol + rtol·scale, where scale is s_i for the mean of state i and s_i·s_j for the
/// covariance entry (i, j), with s_i = max(|μ_i|, √P_ii) over the step's two ends. The
/// covariance error is thus judged on the correlation scale (like `covrel`), independently of
/// units; atol (in the model's units, squared for covariances) only matters for states whose
/// mean and variance are still zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdeOptions {
    /// Relative tolerance (on the scale s_i above).
    pub rtol: f64,
    /// Absolute tolerance, in the model's units.
    pub atol: f64,
    /// Upper bound on the number of attempted steps over the whole integration.
    pub max_steps: usize,
}

impl Default for OdeOptions {
    fn default() -> Self {
        OdeOptions {
            rtol: 1e-10,
            atol: 1e-300,
            max_steps: 10_000_000,
        }
    }
}

/// The right-hand side μ̇ = F(t)μ + B u(t), Ṗ = F(t)P + P F(t)ᵀ + W.
struct Rhs<'m> {
    model: &'m LinearModel,
    n: usize,
    f0: Dense,
    f: Dense,
    w: Dense,
    b: Option<Dense>,
    fp: Dense,
    p: Dense,
}

impl<'m> Rhs<'m> {
    fn new(model: &'m LinearModel) -> Self {
        let n = model.n();
        let f0 = Dense::from_mat(model.f0().as_ref());
        Rhs {
            model,
            n,
            f: f0.clone(),
            f0,
            w: Dense::from_mat(model.gqgt().as_ref()),
            b: model.input().map(|inp| Dense::from_mat(inp.b.as_ref())),
            fp: Dense::zeros(n, n),
            p: Dense::zeros(n, n),
        }
    }

    /// dy ← f(t, y), y = [μ; P row-major].
    fn eval(&mut self, t: f64, y: &[f64], dy: &mut [f64]) {
        let n = self.n;
        if self.model.is_time_varying() {
            self.f.data_mut().copy_from_slice(self.f0.data());
            for e in self.model.f_varying() {
                self.f[(e.row, e.col)] += e.scale * e.profile.eval(t);
            }
            if !self.model.w_varying().is_empty() {
                self.w = Dense::from_mat(self.model.w_at(t).as_ref());
            }
        }
        let (mu, pv) = y.split_at(n);
        let (dmu, dp) = dy.split_at_mut(n);
        for (d, row) in dmu.iter_mut().zip(self.f.data().chunks_exact(n)) {
            *d = row.iter().zip(mu).map(|(a, b)| a * b).sum();
        }
        if let (Some(b), Some(inp)) = (&self.b, self.model.input()) {
            for (c, prof) in inp.u.iter().enumerate() {
                let u = prof.eval(t);
                for i in 0..n {
                    dmu[i] += b[(i, c)] * u;
                }
            }
        }
        self.p.data_mut().copy_from_slice(pv);
        Dense::matmul_into(&mut self.fp, &self.f, &self.p);
        for i in 0..n {
            for j in 0..n {
                dp[i * n + j] = self.fp[(i, j)] + self.fp[(j, i)] + self.w[(i, j)];
            }
        }
    }
}

// Dormand & Prince (1980) RK5(4)7M tableau.
const C: [f64; 7] = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
const A: [[f64; 6]; 7] = [
    [0.0; 6],
    [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
        0.0,
        0.0,
    ],
    [
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
        0.0,
    ],
    [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
    ],
];
/// 5th-order weights minus 4th-order weights (the embedded error estimate).
const E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

/// The moments at `times` (increasing, starting at 0 or later) from the continuous equations
/// Ṗ = F P + P Fᵀ + G Q Gᵀ, μ̇ = F μ + B u, started at t = 0 from μ0, P0.
///
/// # Algorithm
/// Dormand–Prince 5(4) with local extrapolation and FSAL, the step-size rule
/// h ← h·min(5, max(0.2, 0.9·err^(−1/5))), Hairer's initial step-size heuristic, and every
/// epoch hit exactly (a step that would pass an epoch is shortened to end on it; the
/// unshortened size is kept for the next step). F(t) and u(t) are evaluated at the stage times,
/// i.e. continuously — unlike the discrete route, which holds them per (sub-)step, so for a
/// time-varying model the two differ by the discrete route's O(h) (left) or O(h²) (midpoint)
/// error, and for a non-constant u by the zero-order hold.
///
/// # Correctness
/// The global error is a modest multiple of `rtol` on the correlation scale for the smooth
/// linear problems here (checked against closed forms and the discrete route in
/// `tests/propagation.rs`). P stays exactly symmetric: the right-hand side is symmetric
/// entrywise in floating point and the stages are linear combinations.
///
/// # Errors
/// More than `opts.max_steps` attempted steps, a step size that underflows, or non-finite values.
pub fn continuous_moments(
    model: &LinearModel,
    times: &[f64],
    opts: OdeOptions,
) -> Result<Analytic, NumericalError> {
    let ctx = "continuous covariance route";
    let n = model.n();
    let dim = n + n * n;
    if times.windows(2).any(|w| w[1] < w[0]) || times.first().is_some_and(|&t| t < 0.0) {
        return Err(NumericalError::new(
            ctx,
            "epochs must be non-negative and increasing",
        ));
    }
    let mut rhs = Rhs::new(model);
    let mut y = vec![0.0; dim];
    y[..n].copy_from_slice(model.x0_mean());
    {
        let mut p0 = Dense::from_mat(model.p0().as_ref());
        p0.symmetrize();
        y[n..].copy_from_slice(p0.data());
    }
    let mut out = Analytic {
        times: Vec::with_capacity(times.len()),
        mean: Vec::with_capacity(times.len()),
        cov: Vec::with_capacity(times.len()),
    };
    let record = |y: &[f64], t: f64, out: &mut Analytic| {
        out.times.push(t);
        out.mean.push(y[..n].to_vec());
        let mut p = Dense::from_fn(n, n, |i, j| y[n + i * n + j]);
        p.symmetrize();
        out.cov.push(p.to_mat());
    };
    let mut k: Vec<Vec<f64>> = vec![vec![0.0; dim]; 7];
    let mut ytmp = vec![0.0; dim];
    let mut ynew = vec![0.0; dim];
    let mut t = 0.0_f64;
    rhs.eval(t, &y, &mut k[0]);
    let mut h = 0.0_f64;
    let mut steps = 0usize;
    for &target in times {
        if target == t {
            record(&y, t, &mut out);
            continue;
        }
        if h == 0.0 {
            h = initial_step(&mut rhs, t, &y, &k[0], target - t, &opts, n);
        }
        while t < target {
            steps += 1;
            if steps > opts.max_steps {
                return Err(NumericalError::new(
                    ctx,
                    format!("more than {} steps before t = {target} s", opts.max_steps),
                ));
            }
            let remaining = target - t;
            // Land exactly on the epoch (and do not leave a sliver of < 1e-12 of a step).
            let clipped = h >= remaining * (1.0 - 1e-12);
            let hs = if clipped { remaining } else { h };
            // Stages 2..6.
            for s in 1..6 {
                for (idx, v) in ytmp.iter_mut().enumerate() {
                    let mut acc = y[idx];
                    for (r, kr) in k.iter().enumerate().take(s) {
                        let a = A[s][r];
                        if a != 0.0 {
                            acc += hs * a * kr[idx];
                        }
                    }
                    *v = acc;
                }
                rhs.eval(t + C[s] * hs, &ytmp, &mut k[s]);
            }
            // The 5th-order solution, and stage 7 at it (first stage of the next step: FSAL).
            for (idx, v) in ynew.iter_mut().enumerate() {
                let mut acc = y[idx];
                for (r, kr) in k.iter().enumerate().take(6) {
                    let a = A[6][r];
                    if a != 0.0 {
                        acc += hs * a * kr[idx];
                    }
                }
                *v = acc;
            }
            rhs.eval(t + hs, &ynew, &mut k[6]);
            let err = error_norm(&k, &y, &ynew, hs, &opts, n);
            if !err.is_finite() {
                return Err(NumericalError::new(
                    ctx,
                    format!("non-finite values near t = {t} s"),
                ));
            }
            if err <= 1.0 {
                t = if clipped { target } else { t + hs };
                std::mem::swap(&mut y, &mut ynew);
                k.swap(0, 6);
                let fac = if err == 0.0 {
                    5.0
                } else {
                    (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
                };
                // A clipped step says little about the natural step size: keep h unless the
                // clipped step itself asked for a smaller one.
                h = if clipped {
                    h.min(hs * fac).max(hs)
                } else {
                    hs * fac
                };
            } else {
                h = hs * (0.9 * err.powf(-0.2)).clamp(0.2, 1.0);
            }
            if h <= f64::EPSILON * t.abs().max(1e-300) {
                return Err(NumericalError::new(
                    ctx,
                    format!("step size underflow at t = {t} s"),
                ));
            }
        }
        record(&y, t, &mut out);
    }
    Ok(out)
}

/// Tolerance scale of every component (see [`OdeOptions`]).
fn error_norm(k: &[Vec<f64>], y: &[f64], ynew: &[f64], h: f64, opts: &OdeOptions, n: usize) -> f64 {
    let s: Vec<f64> = (0..n)
        .map(|i| {
            let p_old = y[n + i * n + i].abs().sqrt();
            let p_new = ynew[n + i * n + i].abs().sqrt();
            y[i].abs().max(ynew[i].abs()).max(p_old).max(p_new)
        })
        .collect();
    let mut worst = 0.0_f64;
    for idx in 0..y.len() {
        let mut e = 0.0;
        for (r, kr) in k.iter().enumerate() {
            if E[r] != 0.0 {
                e += E[r] * kr[idx];
            }
        }
        let e = (h * e).abs();
        let scale = if idx < n {
            s[idx]
        } else {
            let (i, j) = ((idx - n) / n, (idx - n) % n);
            s[i] * s[j]
        };
        let tol = opts.atol + opts.rtol * scale;
        worst = worst.max(e / tol);
    }
    worst
}

/// Hairer, Nørsett & Wanner, Solving ODEs I, §II.4 (starting step size), in our norm.
fn initial_step(
    rhs: &mut Rhs<'_>,
    t: f64,
    y: &[f64],
    f0: &[f64],
    span: f64,
    opts: &OdeOptions,
    n: usize,
) -> f64 {
    let scale: Vec<f64> = (0..y.len())
        .map(|idx| {
            let sd = |i: usize| y[i].abs().max(y[n + i * n + i].abs().sqrt());
            let s = if idx < n {
                sd(idx)
            } else {
                let (i, j) = ((idx - n) / n, (idx - n) % n);
                sd(i) * sd(j)
            };
            opts.atol + opts.rtol * s
        })
        .collect();
    let norm = |v: &[f64]| {
        v.iter()
            .zip(&scale)
            .map(|(x, s)| (x / s).abs())
            .fold(0.0_f64, f64::max)
    };
    let d0 = norm(y);
    let d1 = norm(f0);
    let mut h0 = if d0 < 1e-5 || d1 < 1e-5 {
        1e-6 * span
    } else {
        0.01 * d0 / d1
    };
    h0 = h0.min(span);
    let y1: Vec<f64> = y.iter().zip(f0).map(|(a, b)| a + h0 * b).collect();
    let mut f1 = vec![0.0; y.len()];
    rhs.eval(t + h0, &y1, &mut f1);
    let diff: Vec<f64> = f1.iter().zip(f0).map(|(a, b)| a - b).collect();
    let d2 = norm(&diff) / h0;
    let h1 = if d1.max(d2) <= 1e-15 {
        (h0 * 1e-3).max(1e-6 * span)
    } else {
        (0.01 / d1.max(d2)).powf(0.2)
    };
    (100.0 * h0).min(h1).min(span).max(1e-12 * span)
}

/// The continuous route at the epochs of `grid`.
pub fn continuous_on_grid(
    model: &LinearModel,
    grid: &TimeGrid,
    opts: OdeOptions,
) -> Result<Analytic, NumericalError> {
    let times: Vec<f64> = (0..=grid.steps()).map(|k| grid.time(k)).collect();
    continuous_moments(model, &times, opts)
}

// ------------------------------------------------------------------------------------------------
// Steady state
// ------------------------------------------------------------------------------------------------

/// The steady-state covariance of a stable LTI model: the solution of
/// F P + P Fᵀ + G Q Gᵀ = 0 (see [`lyapunov`]).
///
/// # Errors
/// A time-varying model, or an F that is not Hurwitz.
pub fn steady_state(model: &LinearModel) -> Result<Mat<f64>, NumericalError> {
    if model.is_time_varying() {
        return Err(NumericalError::new(
            "steady state",
            "the model is time-varying; a steady state exists only for LTI models",
        ));
    }
    lyapunov(model.f0().as_ref(), model.gqgt().as_ref())
}

/// Solves the continuous Lyapunov equation F P + P Fᵀ + W = 0 for symmetric P.
///
/// # Algorithm
/// For a Hurwitz F the solution is the steady-state covariance P∞ = ∫₀^∞ e^{Fs} W e^{Fᵀs} ds,
/// the limit of the exact Qd(T) as T grows: P∞ − Qd(T) = e^{FT} P∞ e^{FᵀT}. With λ the slowest
/// decay rate (the smallest |Re| of F's eigenvalues) and T = 40/λ, that remainder is below
/// e^{−80} ≈ 10⁻³⁵ of P∞ (times F's transient growth): Qd(T) is P∞ to double precision. Qd(T)
/// comes from the exact path of the discretization (balanced series on T/2ˢ, then s doublings
/// with Φ from expm at each level: `docs/models.md` §2.2), which sums positive semi-definite
/// terms only. Cost O(n³ log(‖F‖/λ)) — n = 100 in a fraction of a second — where the
/// vectorized solve of the n(n+1)/2 unknowns would be O(n⁶).
///
/// # Correctness
/// A unique solution exists when no two eigenvalues of F sum to zero; for a Hurwitz F it is the
/// limit of P(t) (and of the discrete recursion). The residual is checked after the solve.
///
/// # Errors
/// F not Hurwitz (an eigenvalue with real part ≥ −1e-12·‖F‖₁: an integrator, a random constant
/// or an unstable mode has no steady state), or a residual that shows the solve failed.
pub fn lyapunov(f: MatRef<'_, f64>, w: MatRef<'_, f64>) -> Result<Mat<f64>, NumericalError> {
    let ctx = "steady state (Lyapunov equation)";
    let n = f.nrows();
    assert!(f.ncols() == n && w.nrows() == n && w.ncols() == n);
    if n == 0 {
        return Ok(Mat::zeros(0, 0));
    }
    let fnorm = crate::linalg::norm1(f);
    let ev = f
        .eigenvalues()
        .map_err(|e| NumericalError::new(ctx, format!("eigenvalues of F failed: {e:?}")))?;
    let worst = ev.iter().map(|z| z.re).fold(f64::NEG_INFINITY, f64::max);
    // NaN real parts (failed eigensolver) count as not Hurwitz too.
    if worst.is_nan() || worst >= -1e-12 * fnorm {
        return Err(NumericalError::new(
            ctx,
            format!(
                "F is not Hurwitz (an eigenvalue has real part {worst:.3e}): a model with an \
                 integrator, a random constant or an unstable mode has no steady state"
            ),
        ));
    }
    let t = 40.0 / -worst;
    let mut ws = Dense::from_mat(w);
    ws.symmetrize();
    let (q, _) = crate::discrete::steady_state_integral(&Dense::from_mat(f), &ws, t);
    let p = q.to_mat();
    // Residual check, relative to the size of the terms.
    let fp = f * &p;
    let mut res = 0.0_f64;
    let mut size = 0.0_f64;
    for i in 0..n {
        for j in 0..n {
            res = res.max((fp[(i, j)] + fp[(j, i)] + w[(i, j)]).abs());
            size = size.max(fp[(i, j)].abs()).max(w[(i, j)].abs());
        }
    }
    if !res.is_finite() || res > 1e-8 * size.max(f64::MIN_POSITIVE) {
        return Err(NumericalError::new(
            ctx,
            format!("the solve is inaccurate (residual {res:.3e} against terms of {size:.3e})"),
        ));
    }
    Ok(p)
}

// ------------------------------------------------------------------------------------------------
// Moments of derived quantities: the joint stack, the measurements
// ------------------------------------------------------------------------------------------------

/// The analytic moments of the stacked vector [x(k_1); …; x(k_C)] over `steps` (increasing):
/// the mean (C·n) and the covariance ((C·n)², row-major, exactly symmetric) with diagonal
/// blocks P_{k_i} and off-diagonal blocks Cov(x_{k_j}, x_{k_i}) = Φ(k_j, k_i) P_{k_i} for
/// k_i ≤ k_j (`docs/statistics.md`, the joint-in-time test). `mean(k)`, `cov(k)` give μ_k, P_k.
pub fn joint_moments<'p>(
    dm: &DiscreteModel,
    steps: &[usize],
    mean: impl Fn(usize) -> &'p [f64],
    cov: impl Fn(usize) -> MatRef<'p, f64>,
) -> (Vec<f64>, Vec<f64>) {
    // Every block Φ(k_b, k_a) P_{k_a}, a ≤ b, from one walk over the steps.
    let cross = joint_cross_covariances(dm, steps, &cov);
    assemble_joint(dm.n(), steps, mean, &cross)
}

/// The analytic moments of the measurement y = H x + v given μ, P of x: H μ (m) and
/// H P Hᵀ + R (m·m, row-major, exactly symmetric).
pub fn measurement_moments(
    h: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    mean: &[f64],
    cov: MatRef<'_, f64>,
) -> (Vec<f64>, Vec<f64>) {
    let (m, n) = (h.nrows(), h.ncols());
    let y_mean = (0..m)
        .map(|i| (0..n).map(|j| h[(i, j)] * mean[j]).sum())
        .collect();
    let mut y_cov = Dense::sandwich(&Dense::from_mat(h), &Dense::from_mat(cov));
    y_cov.axpy(1.0, &Dense::from_mat(r));
    y_cov.symmetrize();
    (y_mean, y_cov.into_data())
}

// ------------------------------------------------------------------------------------------------
// The streamed analytic side
// ------------------------------------------------------------------------------------------------

/// The discrete recursion one step at a time from given step matrices, keeping only μ_k, P_k:
/// what a long run propagates segment by segment. The same arithmetic as [`Propagator`].
#[derive(Debug, Clone)]
pub struct StepPropagator {
    n: usize,
    k: usize,
    mean: Vec<f64>,
    cov: Dense,
    phi: Dense,
    qd: Dense,
    next_mean: Vec<f64>,
    phi_p: Dense,
    next_cov: Dense,
}

impl StepPropagator {
    /// Starts at epoch 0 with μ0, P0 (P0 is symmetrized).
    pub fn new(x0_mean: &[f64], p0: MatRef<'_, f64>) -> Self {
        let n = x0_mean.len();
        assert!(p0.nrows() == n && p0.ncols() == n, "P0 has the wrong shape");
        let mut cov = Dense::from_mat(p0);
        cov.symmetrize();
        StepPropagator {
            n,
            k: 0,
            mean: x0_mean.to_vec(),
            cov,
            phi: Dense::zeros(n, n),
            qd: Dense::zeros(n, n),
            next_mean: vec![0.0; n],
            phi_p: Dense::zeros(n, n),
            next_cov: Dense::zeros(n, n),
        }
    }

    /// The current epoch k.
    pub fn epoch(&self) -> usize {
        self.k
    }
    /// μ_k.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }
    /// P_k, row-major n·n.
    pub fn cov(&self) -> &[f64] {
        self.cov.data()
    }

    /// Advances by step k: μ ← Φ_k μ + Γ_k u_k, P ← Φ_k P Φ_kᵀ + Qd_k.
    pub fn advance(&mut self, step: StepRef<'_>) {
        let n = self.n;
        self.phi.data_mut().copy_from_slice(step.phi);
        self.qd.data_mut().copy_from_slice(step.qd);
        for (i, v) in self.next_mean.iter_mut().enumerate() {
            let row = &self.phi.data()[i * n..(i + 1) * n];
            *v = row.iter().zip(&self.mean).map(|(a, b)| a * b).sum();
        }
        if let Some(g) = step.input {
            for (v, gi) in self.next_mean.iter_mut().zip(g) {
                *v += gi;
            }
        }
        std::mem::swap(&mut self.mean, &mut self.next_mean);
        Dense::sandwich_into(&mut self.next_cov, &mut self.phi_p, &self.phi, &self.cov);
        self.next_cov.axpy(1.0, &self.qd);
        self.next_cov.symmetrize();
        std::mem::swap(&mut self.cov, &mut self.next_cov);
        self.k += 1;
    }

    fn cov_dense(&self) -> &Dense {
        &self.cov
    }
}

/// What the acceptance tests need of the analytic side, gathered in one pass over the steps
/// ([`AnalyticStream`]): μ_k, P_k at the checkpoints, the blocks of the joint-in-time
/// covariance, and Φ_k, Qd_k, Γ_k u_k at the steps of the one-step innovations.
#[derive(Debug, Clone, Default)]
pub struct AnalyticSide {
    /// μ_k and P_k (n·n row-major) at each checkpoint reached.
    pub checkpoints: BTreeMap<usize, (Vec<f64>, Vec<f64>)>,
    /// Cov(x_to, x_from) = Φ(to, from) P_from for every pair from ≤ to of the joint steps.
    pub cross: Option<CrossCovariances>,
    /// Φ_k, Qd_k, L_k and Γ_k u_k at each innovation step k reached.
    pub steps: BTreeMap<usize, (StepData, Option<Vec<f64>>)>,
}

impl AnalyticSide {
    /// μ_k and P_k of a checkpoint (None when it was not reached).
    pub fn at(&self, k: usize) -> Option<(&[f64], &[f64])> {
        self.checkpoints
            .get(&k)
            .map(|(m, p)| (m.as_slice(), p.as_slice()))
    }

    /// The one-step innovations w = x_{k+1} − Φ_k x_k − Γ_k u_k of runs given as rows of n
    /// states (`xk`, `xk1`: runs × n row-major, the same runs in the same order), with the
    /// exact Φ_k and Γ_k u_k; under the model each w is N(0, Qd_k). Returns (w, the rounding
    /// scale of each component, Qd_k exactly symmetric), or None when step k or the epochs k,
    /// k + 1 were not kept.
    ///
    /// The scale is the magnitude on which rounding of x (or of its text) acts: w_i is the
    /// difference of x_{k+1,i} and Σ_j Φ_ij x_{k,j}, so its rounding scales with
    /// |x_{k+1,i}| + Σ_j |Φ_ij x_{k,j}|, taken with |μ| + σ for |x|.
    pub fn one_step_innovations(
        &self,
        n: usize,
        k: usize,
        xk: &[f64],
        xk1: &[f64],
    ) -> Option<(Vec<f64>, Vec<f64>, Vec<f64>)> {
        let (step, input) = self.steps.get(&k)?;
        let magnitude = |k: usize| -> Option<Vec<f64>> {
            let (mean, cov) = self.at(k)?;
            Some(
                (0..n)
                    .map(|i| mean[i].abs() + cov[i * n + i].max(0.0).sqrt())
                    .collect(),
            )
        };
        let (mag_k, mag_k1) = (magnitude(k)?, magnitude(k + 1)?);
        let phi = &step.phi;
        let mut w = Vec::with_capacity(xk.len());
        for (a, b) in xk.chunks_exact(n).zip(xk1.chunks_exact(n)) {
            for i in 0..n {
                let row = &phi[i * n..(i + 1) * n];
                let predicted: f64 = row.iter().zip(a).map(|(p, x)| p * x).sum();
                w.push(b[i] - predicted - input.as_ref().map_or(0.0, |g| g[i]));
            }
        }
        let scale = (0..n)
            .map(|i| {
                let row = &phi[i * n..(i + 1) * n];
                let predicted: f64 = (0..n).map(|j| row[j].abs() * mag_k[j]).sum();
                mag_k1[i] + predicted
            })
            .collect();
        let mut qd = Dense::from_fn(n, n, |i, j| step.qd[i * n + j]);
        qd.symmetrize();
        Some((w, scale, qd.into_data()))
    }

    /// The analytic moments of [x(k_1); …; x(k_C)] over `steps` (all of them joint steps and
    /// checkpoints): the mean (C·n) and the covariance ((C·n)², row-major, exactly symmetric),
    /// as [`joint_moments`] computes them.
    pub fn joint_moments(&self, n: usize, steps: &[usize]) -> Option<(Vec<f64>, Vec<f64>)> {
        let cross = self.cross.as_ref()?;
        if steps.iter().any(|k| !self.checkpoints.contains_key(k))
            || steps.iter().any(|k| cross.steps.binary_search(k).is_err())
        {
            return None;
        }
        Some(assemble_joint(
            n,
            steps,
            |k| self.checkpoints[&k].0.as_slice(),
            cross,
        ))
    }
}

/// The stacked mean and covariance over `steps` from the cross-covariance blocks.
fn assemble_joint<'a>(
    n: usize,
    steps: &[usize],
    mean: impl Fn(usize) -> &'a [f64],
    cross: &CrossCovariances,
) -> (Vec<f64>, Vec<f64>) {
    let d = steps.len() * n;
    let mut a_mean = vec![0.0; d];
    let mut a_cov = Dense::zeros(d, d);
    for (bi, &ki) in steps.iter().enumerate() {
        a_mean[bi * n..(bi + 1) * n].copy_from_slice(mean(ki));
        for (bj, &kj) in steps.iter().enumerate() {
            // Cov(x_ki, x_kj): Φ(ki, kj) P_kj when ki ≥ kj, else its transpose.
            let (block, transposed) = if ki >= kj {
                (cross.get(kj, ki), false)
            } else {
                (cross.get(ki, kj), true)
            };
            for i in 0..n {
                for j in 0..n {
                    a_cov[(bi * n + i, bj * n + j)] = if transposed {
                        block[(j, i)]
                    } else {
                        block[(i, j)]
                    };
                }
            }
        }
    }
    // Exact symmetry of the analytic stack (the blocks come from two products).
    a_cov.symmetrize();
    (a_mean, a_cov.into_data())
}

/// Which epochs an [`AnalyticStream`] looks at.
#[derive(Debug, Clone, Default)]
pub struct AnalyticPlan {
    /// Emit μ_k, P_k at epochs 0, r, 2r, … and K (r = `record_every` ≥ 1; 0 emits nothing).
    pub record_every: usize,
    /// Keep μ_k, P_k at these steps.
    pub checkpoints: Vec<usize>,
    /// Build the joint-in-time blocks over these steps (each a checkpoint).
    pub joint: Vec<usize>,
    /// Keep Φ_k, Qd_k, Γ_k u_k at these steps.
    pub innovation_steps: Vec<usize>,
}

/// The analytic side of a run, streamed: [`StepPropagator`] through the segments of a
/// discretization, handing μ_k, P_k at the recorded epochs to the caller and keeping what the
/// acceptance tests need ([`AnalyticSide`]) — memory independent of the number of steps.
#[derive(Debug, Clone)]
pub struct AnalyticStream {
    prop: StepPropagator,
    steps: usize,
    plan: AnalyticPlan,
    side: AnalyticSide,
    /// The joint walk: the distinct joint steps, the next one to reach, the running products
    /// Φ(k, k_i) of the steps passed, the blocks closed so far.
    joint: Vec<usize>,
    joint_next: usize,
    acc: Vec<Dense>,
    /// P at each joint step passed.
    joint_p: Vec<Dense>,
    blocks: Vec<Option<Mat<f64>>>,
    tmp: Dense,
    phi: Dense,
}

impl AnalyticStream {
    /// Starts at epoch 0 with μ0, P0 on a grid of `steps` steps.
    pub fn new(x0_mean: &[f64], p0: MatRef<'_, f64>, steps: usize, mut plan: AnalyticPlan) -> Self {
        let n = x0_mean.len();
        for list in [
            &mut plan.checkpoints,
            &mut plan.joint,
            &mut plan.innovation_steps,
        ] {
            list.sort_unstable();
            list.dedup();
        }
        let joint = plan.joint.clone();
        let m = joint.len();
        AnalyticStream {
            prop: StepPropagator::new(x0_mean, p0),
            steps,
            plan,
            side: AnalyticSide::default(),
            joint,
            joint_next: 0,
            acc: Vec::with_capacity(m),
            joint_p: Vec::with_capacity(m),
            blocks: vec![None; m * m],
            tmp: Dense::zeros(n, n),
            phi: Dense::zeros(n, n),
        }
    }

    /// The epoch the stream is at.
    pub fn epoch(&self) -> usize {
        self.prop.epoch()
    }

    /// What happens at epoch k before its step: emit, keep, close the joint blocks ending here.
    fn visit(&mut self, emit: &mut MomentVisitor<'_>) {
        let k = self.prop.epoch();
        let r = self.plan.record_every;
        if r > 0 && (k.is_multiple_of(r) || k == self.steps) {
            emit(k, self.prop.mean(), self.prop.cov());
        }
        if self.plan.checkpoints.binary_search(&k).is_ok() {
            self.side
                .checkpoints
                .insert(k, (self.prop.mean().to_vec(), self.prop.cov().to_vec()));
        }
        let m = self.joint.len();
        if self.joint_next < m && self.joint[self.joint_next] == k {
            // Φ(k, k_i) P_{k_i} for every joint step k_i passed, then the diagonal block P_k.
            let j = self.joint_next;
            let n = self.prop.n;
            for (i, a) in self.acc.iter().enumerate() {
                let p_i = &self.joint_p[i];
                self.blocks[i * m + j] = Some(Dense::matmul(a, p_i).to_mat());
            }
            let p = self.prop.cov_dense().clone();
            let id = Dense::identity(n);
            self.blocks[j * m + j] = Some(Dense::matmul(&id, &p).to_mat());
            self.joint_p.push(p);
            self.acc.push(id);
            self.joint_next += 1;
        }
    }

    /// Advances through the steps of `seg` (which must start at the stream's epoch), calling
    /// `emit(k, μ_k, P_k)` at each recorded epoch, epoch 0 included.
    pub fn advance(&mut self, seg: &Segment, emit: &mut MomentVisitor<'_>) {
        assert_eq!(
            seg.k0(),
            self.epoch(),
            "the segment does not start at the stream's epoch"
        );
        if self.epoch() == 0 {
            self.visit(emit);
        }
        for k in seg.k0()..seg.k1() {
            let step = seg.step(k);
            if self.plan.innovation_steps.binary_search(&k).is_ok() {
                self.side.steps.insert(
                    k,
                    (
                        StepData {
                            phi: step.phi.to_vec(),
                            qd: step.qd.to_vec(),
                            factor: step.factor.to_vec(),
                        },
                        step.input.map(<[f64]>::to_vec),
                    ),
                );
            }
            if self.joint_next < self.joint.len() && !self.acc.is_empty() {
                self.phi.data_mut().copy_from_slice(step.phi);
                for a in self.acc.iter_mut() {
                    Dense::matmul_into(&mut self.tmp, &self.phi, a);
                    std::mem::swap(a, &mut self.tmp);
                }
            }
            self.prop.advance(step);
            self.visit(emit);
        }
    }

    /// What the acceptance tests need, over the epochs passed.
    pub fn finish(mut self) -> AnalyticSide {
        let reached = self.joint_next;
        if reached > 0 {
            let m = self.joint.len();
            let mut blocks = vec![None; reached * reached];
            for i in 0..reached {
                for j in i..reached {
                    blocks[i * reached + j] = self.blocks[i * m + j].take();
                }
            }
            self.side.cross = Some(CrossCovariances {
                steps: self.joint[..reached].to_vec(),
                blocks,
            });
        }
        self.side
    }
}
