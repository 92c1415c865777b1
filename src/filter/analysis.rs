//! Covariance analysis of a design filter against the truth: the exact mean and covariance of
//! the estimation error e = T x − x̂ of a (possibly suboptimal) Kalman filter, with no Monte
//! Carlo (`docs/filters.md` §3; SPEC §1.6; Gelb 1974 §7.2, Maybeck 1979 §6.8).
//!
//! Owns the filter's own recursion (predict with its Φ̂, Q̂d; Joseph-form update with its Ĥ, R̂)
//! and the augmented system z = [x; x̂] driven by the *true* noise: the truth's Qd and its R on
//! the processed channels. K_k does not depend on the data, so z is linear Gauss–Markov and its
//! mean and covariance propagate exactly. It walks both discretizations one segment at a time
//! (memory flat in the number of steps) on the same Φ_k, Qd_k the simulator uses.

use faer::Mat;

use super::design::{DesignDynamics, FilterDesign};
use super::rowmap::RowMap;
use crate::discrete::{Discretizer, QdMethod, Segment};
use crate::error::{Error, NumericalError};
use crate::linalg::Dense;
use crate::model::{LinearModel, TimeGrid};

/// Steps per discretization segment of the walk.
const SEGMENT_STEPS: usize = 1024;

/// The moments of one filter at one step (after the update when the step is a measurement
/// epoch).
#[derive(Debug, Clone)]
pub struct FilterMoments {
    /// The step k.
    pub step: usize,
    /// μ_e = T μ_x − μ_x̂ (m_d).
    pub error_mean: Vec<f64>,
    /// P_e = [T, −I] C [T, −I]ᵀ, the actual error covariance (m_d × m_d).
    pub error_cov: Mat<f64>,
    /// P̂_k, the covariance the filter reports.
    pub reported: Mat<f64>,
    /// At a measurement epoch the filter processed: its innovation.
    pub innovation: Option<Innovation>,
}

/// The innovation ν = y − Ĥ x̂⁻ at a measurement epoch.
#[derive(Debug, Clone)]
pub struct Innovation {
    /// S = Ĥ P̂⁻ Ĥᵀ + R̂, what the filter believes.
    pub reported: Mat<f64>,
    /// E ν (zero when the filter is unbiased).
    pub actual_mean: Vec<f64>,
    /// Cov ν = [H, −Ĥ] C⁻ [H, −Ĥ]ᵀ + R over the processed channels.
    pub actual_cov: Mat<f64>,
}

/// What a whole walk found, beyond the recorded moments.
#[derive(Debug, Clone, PartialEq)]
pub struct AnalysisSummary {
    /// Per design state, max over every step of √(P_e,ii / P̂_ii): above 1 the filter is
    /// optimistic about that state (∞ when P̂_ii = 0 < P_e,ii; 1 when both are 0).
    pub max_sigma_ratio: Vec<f64>,
}

/// One step's Φ_k, Qd_k and Γ_k u_k (when there is a known input).
struct StepMats {
    phi: Dense,
    qd: Dense,
    input: Option<Vec<f64>>,
}

impl StepMats {
    fn of(s: crate::discrete::StepRef<'_>, n: usize) -> Self {
        StepMats {
            phi: Dense::from_fn(n, n, |i, j| s.phi[i * n + j]),
            qd: Dense::from_fn(n, n, |i, j| s.qd[i * n + j]),
            input: s.input.map(<[f64]>::to_vec),
        }
    }
}

/// The discretization of one side, a segment at a time.
pub(crate) struct Side<'m> {
    disc: Discretizer<'m>,
    seg: Option<Segment>,
}

impl<'m> Side<'m> {
    fn new(model: &'m LinearModel, grid: &TimeGrid) -> Result<Self, NumericalError> {
        Ok(Side {
            disc: Discretizer::new(model, grid, QdMethod::Exact)?,
            seg: None,
        })
    }

    /// Step k's matrices.
    fn step(&mut self, k: usize) -> Result<StepMats, Error> {
        let inside = self
            .seg
            .as_ref()
            .is_some_and(|s| (s.k0()..s.k1()).contains(&k));
        if !inside {
            let k1 = (k + SEGMENT_STEPS).min(self.disc.n_steps());
            let reuse = self.seg.take();
            self.seg = Some(self.disc.segment_into(k, k1, reuse)?.0);
        }
        let s = self.seg.as_ref().expect("a segment").step(k);
        Ok(StepMats::of(s, self.disc.n()))
    }
}

/// The design's dynamics step by step.
pub(crate) enum DesignSide<'m> {
    /// The matched filter's: the truth's own exact steps (`FilterWalk::truth_step`).
    Truth,
    Continuous(Box<Side<'m>>),
    Discrete(Dense, Dense),
}

impl DesignSide<'_> {
    fn step(&mut self, k: usize) -> Result<StepMats, Error> {
        match self {
            DesignSide::Truth => unreachable!("the truth's steps come from FilterWalk::truth_step"),
            DesignSide::Continuous(s) => s.step(k),
            DesignSide::Discrete(phi, qd) => Ok(StepMats {
                phi: phi.clone(),
                qd: qd.clone(),
                input: None,
            }),
        }
    }
}

/// A · v.
fn mv(a: &Dense, v: &[f64]) -> Vec<f64> {
    (0..a.rows())
        .map(|i| (0..a.cols()).map(|j| a[(i, j)] * v[j]).sum())
        .collect()
}

fn dense(a: &Mat<f64>) -> Dense {
    Dense::from_mat(a.as_ref())
}

fn t(a: &Dense) -> Dense {
    Dense::from_fn(a.cols(), a.rows(), |i, j| a[(j, i)])
}

/// Largest dimension the walk multiplies with plain loops (no dispatch: a walk makes a dozen
/// small products per step per filter); larger ones go through [`Dense`]'s kernel.
const LOOP_DIM: usize = 8;

fn small(a: &Dense, b: &Dense) -> bool {
    a.rows().max(a.cols()).max(b.rows()).max(b.cols()) <= LOOP_DIM
}

fn mm(a: &Dense, b: &Dense) -> Dense {
    if !small(a, b) {
        return Dense::matmul(a, b);
    }
    let (m, k, n) = (a.rows(), a.cols(), b.cols());
    assert_eq!(k, b.rows(), "mm: inner dimensions differ");
    let (ad, bd) = (a.data(), b.data());
    let mut c = Dense::zeros(m, n);
    let cd = c.data_mut();
    for i in 0..m {
        for p in 0..k {
            let aip = ad[i * k + p];
            for j in 0..n {
                cd[i * n + j] += aip * bd[p * n + j];
            }
        }
    }
    c
}

/// A · Bᵀ.
fn mm_t(a: &Dense, b: &Dense) -> Dense {
    let mut c = Dense::zeros(a.rows(), b.rows());
    if !small(a, b) {
        Dense::matmul_bt_into(&mut c, a, b);
        return c;
    }
    let (m, k, n) = (a.rows(), a.cols(), b.rows());
    assert_eq!(k, b.cols(), "mm_t: inner dimensions differ");
    let (ad, bd) = (a.data(), b.data());
    let cd = c.data_mut();
    for i in 0..m {
        for j in 0..n {
            let mut acc = 0.0;
            for p in 0..k {
                acc += ad[i * k + p] * bd[j * k + p];
            }
            cd[i * n + j] = acc;
        }
    }
    c
}

/// A X Aᵀ (X symmetric), exactly symmetric.
fn congruence(a: &Dense, x: &Dense) -> Dense {
    if !small(a, x) {
        return Dense::sandwich(a, x);
    }
    let ax = mm(a, x);
    let mut out = mm_t(&ax, a);
    out.symmetrize();
    out
}

/// a ← a + b.
fn add(a: &mut Dense, b: &Dense) {
    a.axpy(1.0, b);
}

/// The inverse of a symmetric positive definite matrix by Cholesky; `None` when it is not
/// positive definite.
pub fn spd_inverse(a: &Mat<f64>) -> Option<Mat<f64>> {
    let n = a.nrows();
    let mut l = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        let d = d.sqrt();
        l[(j, j)] = d;
        for i in j + 1..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = s / d;
        }
    }
    // L⁻¹ by forward substitution, then A⁻¹ = L⁻ᵀ L⁻¹.
    let mut li = Mat::<f64>::zeros(n, n);
    for c in 0..n {
        for i in c..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in c..i {
                s -= l[(i, k)] * li[(k, c)];
            }
            li[(i, c)] = s / l[(i, i)];
        }
    }
    let li = dense(&li);
    let mut inv = mm(&t(&li), &li);
    inv.symmetrize();
    Some(inv.to_mat())
}

/// The truth's H rows of the processed channels and its R on them.
fn truth_channels(truth: &LinearModel, design: &FilterDesign) -> (Dense, Dense) {
    let (n, c) = (truth.n(), design.channels.len());
    let h = truth.h().cloned().unwrap_or_else(|| Mat::zeros(0, n));
    let r = truth.r().cloned().unwrap_or_else(|| Mat::zeros(0, 0));
    let ch = &design.channels;
    (
        Dense::from_fn(c, n, |i, j| h[(ch[i], j)]),
        Dense::from_fn(c, c, |i, j| r[(ch[i], ch[j])]),
    )
}

/// Walks the filter `design` against `truth` on `grid` (measurements every
/// `measurement_every` steps, step 0 included) and calls `visit` at every step `record` picks.
/// [`FilterWalk`] is the same walk one segment at a time, with what the simulator needs.
///
/// # Correctness
/// `tests/filters.rs`: the matched filter's P_e equals its P̂; the scalar steady state is the
/// discrete Riccati root; no correction leaves the truth's P; a direct Monte Carlo of the truth
/// and the filter written in the test agrees.
///
/// # Errors
/// A discretization failure, or an innovation covariance S that is not positive definite.
pub fn analyze(
    truth: &LinearModel,
    grid: &TimeGrid,
    measurement_every: usize,
    design: &FilterDesign,
    record: &dyn Fn(usize) -> bool,
    visit: &mut dyn FnMut(FilterMoments),
) -> Result<AnalysisSummary, Error> {
    let mut walk = FilterWalk::new(truth, grid, measurement_every, design, true, &[])?;
    let mut sink = VisitMoments { record, visit };
    walk.advance(grid.steps(), &mut sink)?;
    Ok(walk.summary())
}

struct VisitMoments<'a, 'b> {
    record: &'a dyn Fn(usize) -> bool,
    visit: &'b mut dyn FnMut(FilterMoments),
}

impl WalkSink for VisitMoments<'_, '_> {
    fn wants_moments(&self, k: usize) -> bool {
        (self.record)(k)
    }
    fn moments(&mut self, m: FilterMoments) {
        (self.visit)(m)
    }
}

/// What a [`FilterWalk`] hands out as it goes; every method defaults to ignoring it.
pub trait WalkSink {
    /// The design's step k → k + 1: Φ̂_k (m_d × m_d, row-major) and Γ̂_k û_k (None without a
    /// known input).
    fn design_step(&mut self, _k: usize, _phi: &[f64], _input: Option<&[f64]>) {}
    /// The gain K_k (m_d × channels) at measurement epoch k.
    fn gain(&mut self, _k: usize, _gain: &Mat<f64>) {}
    /// Whether the moments at epoch k are wanted (an analytic walk only).
    fn wants_moments(&self, _k: usize) -> bool {
        false
    }
    /// The moments at an epoch [`wants_moments`](Self::wants_moments) picked.
    fn moments(&mut self, _m: FilterMoments) {}
}

/// The cross-epoch covariance of the error between two epochs k_i < k_j of the walk's joint
/// steps: Cov(e_{k_j}, e_{k_i}) (m_d × m_d).
#[derive(Debug, Clone)]
pub struct ErrorCross {
    /// k_i.
    pub from: usize,
    /// k_j.
    pub to: usize,
    /// Cov(e_{k_j}, e_{k_i}).
    pub cov: Mat<f64>,
}

/// The filter against the truth, walked epoch after epoch and resumable: the filter's own
/// recursion (P̂, the gains K_k, its Φ̂_k) always, and with `analytic` the covariance analysis
/// of the augmented [x; e] as in [`analyze`] (and the cross-epoch error covariances between
/// the joint steps).
///
/// # Algorithm (SPEC §1.6, in the coordinates [x; e])
/// The augmented system [x; x̂] is propagated in the equivalent coordinates [x; e],
/// e = T x − x̂ (an exact linear change of variables), so the error covariance is a propagated
/// block and never the difference of large, nearly equal ones (the truth's P grows without
/// bound where the error stays small). With C = [[C_xx, C_xe], [C_ex, C_ee]], from μ_x = μ0,
/// C_xx = P0, μ_e = Tμ0 − x̂0, C_xe = P0Tᵀ, C_ee = TP0Tᵀ, P̂ = P̂0:
/// * update at an epoch: S = ĤP̂⁻Ĥᵀ + R̂, K = P̂⁻ĤᵀS⁻¹, A = I − KĤ, P̂ = AP̂⁻Aᵀ + KR̂Kᵀ
///   (Joseph); x̂ = Ax̂⁻ + K(Hx + v), v ~ N(0, R) the truth's noise on the processed channels,
///   so e⁺ = E x + A e − K v with E = K(ĤT − H):
///   μ_e ← Eμ_x + Aμ_e, C_xe ← C_xx Eᵀ + C_xe Aᵀ,
///   C_ee ← EC_xxEᵀ + EC_xeAᵀ + AC_exEᵀ + AC_eeAᵀ + KRKᵀ;
///   the innovation ν = (H − ĤT)x + Ĥe + v (its actual moments, from the prior);
/// * predict: x' = Φx + Γu + w, e' = D x + Φ̂ e + TΓu − Γ̂û + T w with D = TΦ − Φ̂T:
///   C_xx ← ΦC_xxΦᵀ + Qd, C_xe ← ΦC_xxDᵀ + ΦC_xeΦ̂ᵀ + QdTᵀ,
///   C_ee ← DC_xxDᵀ + DC_xeΦ̂ᵀ + Φ̂C_exDᵀ + Φ̂C_eeΦ̂ᵀ + TQdTᵀ, P̂ ← Φ̂P̂Φ̂ᵀ + Q̂d.
/// * cross-epoch: X = Cov(z_k, e_{k_i}) starts at the e columns of C_{k_i} and is carried by
///   the noise-free maps, [[Φ, 0], [D, Φ̂]] X at a prediction and [[I, 0], [E, A]] X at an
///   update (the matched filter, D = 0 and E = 0, carries only its e rows).
///
/// A matched filter has D = 0 and E = 0 exactly, so its C_ee follows the same operations as P̂.
/// Every covariance is symmetrized after each step.
pub struct FilterWalk<'m> {
    design: &'m FilterDesign,
    truth: &'m LinearModel,
    grid: TimeGrid,
    analytic: bool,
    truth_side: Option<Side<'m>>,
    design_side: DesignSide<'m>,
    tm: Dense,
    /// When every row of T is a unit row: the truth state each design state selects (the
    /// products with T are then exact copies, done as such).
    select: Option<Vec<usize>>,
    h_hat: Dense,
    r_hat: Dense,
    r_true: Dense,
    g_meas: Dense,
    h_hat_t: Dense,
    /// Whether the error depends on the truth's state (D or E can be nonzero). Not for the
    /// matched filter (`same_as_truth`): T = I, Φ̂_k = Φ_k and Ĥ = H are the truth's own
    /// numbers, so D = TΦ − Φ̂T and H − ĤT are exact zeros and e evolves on its own — its
    /// moments need neither C_xx nor C_xe, and its cross-epoch covariances no truth rows.
    couples: bool,
    updates: bool,
    measurement_every: usize,
    steps: usize,
    /// Truth states carried in z: n when the error couples to the truth, else 0 (z = e).
    nx: usize,
    /// E z, z = [x; e].
    mean: Vec<f64>,
    /// Cov z.
    cov: Dense,
    p: Dense,
    ratio: Vec<f64>,
    /// The next epoch to process.
    next: usize,
    joint: Vec<usize>,
    /// (k_i, Cov(z_k, e_{k_i})) for the joint steps passed: the rows of z, the columns of
    /// e_{k_i} only (the maps act on the rows, column by column, and only e's are asked for).
    cross: Vec<(usize, Dense)>,
    crossed: Vec<ErrorCross>,
    /// The step's map of z and of the design's state (buffers reused step after step).
    map: RowMap,
    map_hat: RowMap,
    scratch: Dense,
    scratch2: Dense,
    scratch_p: Dense,
}

impl<'m> FilterWalk<'m> {
    /// A walk at epoch 0 (nothing processed). Without `analytic` only the filter's own
    /// recursion runs (the truth is not discretized). `joint`: the steps between which the
    /// cross-epoch error covariances are kept (analytic only).
    ///
    /// # Errors
    /// A discretization failure.
    pub fn new(
        truth: &'m LinearModel,
        grid: &TimeGrid,
        measurement_every: usize,
        design: &'m FilterDesign,
        analytic: bool,
        joint: &[usize],
    ) -> Result<Self, Error> {
        let design_side = match &design.dynamics {
            // The matched filter's steps are the truth's (`truth_step`).
            _ if design.same_as_truth => DesignSide::Truth,
            DesignDynamics::Continuous(m) => DesignSide::Continuous(Box::new(Side::new(m, grid)?)),
            DesignDynamics::Discrete { phi, qd, .. } => DesignSide::Discrete(dense(phi), dense(qd)),
        };
        let (h_true, r_true) = truth_channels(truth, design);
        let tm = dense(&design.t);
        let h_hat = dense(&design.h);
        let g_meas = {
            let mut g = h_true;
            g.axpy(-1.0, &mm(&h_hat, &tm));
            g
        };
        let couples = !design.same_as_truth;
        let (n, md) = (truth.n(), design.m_d());
        let nx = if couples { n } else { 0 };
        let mx = truth.x0_mean();
        let me: Vec<f64> = mv(&tm, mx)
            .iter()
            .zip(design.x0_mean())
            .map(|(a, b)| a - b)
            .collect();
        let cxx = dense(truth.p0());
        let cxe = mm_t(&cxx, &tm);
        let cee = congruence(&tm, &cxx);
        // z = [x; e]: μ = [μ0; Tμ0 − x̂0], C = [[P0, P0Tᵀ], [TP0, TP0Tᵀ]] (z = e alone: the
        // last blocks).
        let mean = if couples {
            mx.iter().chain(&me).copied().collect()
        } else {
            me
        };
        let cov = Dense::from_fn(nx + md, nx + md, |i, j| match (i < nx, j < nx) {
            (true, true) => cxx[(i, j)],
            (true, false) => cxe[(i, j - nx)],
            (false, true) => cxe[(j, i - nx)],
            (false, false) => cee[(i - nx, j - nx)],
        });
        let mut joint = joint.to_vec();
        joint.sort_unstable();
        joint.dedup();
        let select = (0..tm.rows())
            .map(|a| {
                let row = &tm.data()[a * tm.cols()..(a + 1) * tm.cols()];
                let ones: Vec<usize> = (0..row.len()).filter(|&j| row[j] == 1.0).collect();
                (ones.len() == 1 && row.iter().filter(|&&v| v != 0.0).count() == 1).then(|| ones[0])
            })
            .collect::<Option<Vec<usize>>>();
        Ok(FilterWalk {
            design,
            truth,
            select,
            grid: grid.clone(),
            analytic,
            truth_side: None,
            design_side,
            h_hat_t: t(&h_hat),
            couples,
            tm,
            h_hat,
            r_hat: dense(&design.r),
            r_true,
            g_meas,
            updates: !design.channels.is_empty() && measurement_every > 0,
            measurement_every,
            steps: grid.steps(),
            nx,
            mean,
            cov,
            p: dense(design.p0()),
            ratio: vec![0.0; md],
            next: 0,
            joint,
            cross: Vec::new(),
            crossed: Vec::new(),
            map: RowMap::default(),
            map_hat: RowMap::default(),
            scratch: Dense::zeros(0, 0),
            scratch2: Dense::zeros(0, 0),
            scratch_p: Dense::zeros(0, 0),
        })
    }

    /// The summary of the epochs processed so far.
    pub fn summary(&self) -> AnalysisSummary {
        AnalysisSummary {
            max_sigma_ratio: self.ratio.clone(),
        }
    }

    /// The cross-epoch error covariances between the joint steps passed so far.
    pub fn crossed(&self) -> &[ErrorCross] {
        &self.crossed
    }

    /// The next epoch the walk will process.
    pub fn next_epoch(&self) -> usize {
        self.next
    }

    /// Processes the epochs up to `k1` (inclusive): before each epoch k > 0 the prediction over
    /// step k − 1, then the update when k is a measurement epoch, then the moments.
    ///
    /// # Errors
    /// A discretization failure, an innovation covariance that is not positive definite, a
    /// non-finite error covariance.
    pub fn advance(&mut self, k1: usize, sink: &mut dyn WalkSink) -> Result<(), Error> {
        self.advance_on(k1, None, sink)
    }

    /// [`advance`](Self::advance) with the truth's exact steps taken from `truth` where it
    /// holds them (the run's own exact segment: the truth is not discretized twice).
    ///
    /// # Errors
    /// As [`advance`](Self::advance).
    pub fn advance_on(
        &mut self,
        k1: usize,
        truth: Option<&Segment>,
        sink: &mut dyn WalkSink,
    ) -> Result<(), Error> {
        let k1 = k1.min(self.steps);
        while self.next <= k1 {
            let k = self.next;
            if k > 0 {
                self.predict(k - 1, truth, sink)?;
            }
            let innovation = self.update(k, sink)?;
            self.epoch_done(k, innovation, sink)?;
            self.next += 1;
        }
        Ok(())
    }

    fn epoch_done(
        &mut self,
        k: usize,
        innovation: Option<Innovation>,
        sink: &mut dyn WalkSink,
    ) -> Result<(), Error> {
        let md = self.design.m_d();
        let e0 = self.nx;
        for (i, r) in self.ratio.iter_mut().enumerate() {
            let pe = if self.analytic {
                self.cov[(e0 + i, e0 + i)]
            } else {
                0.0
            };
            if !(pe.is_finite() && self.p[(i, i)].is_finite()) {
                return Err(NumericalError::new(
                    format!("filter {:?} at step {k}", self.design.name),
                    "its error covariance is not finite (the filter or the truth diverges in double precision)",
                )
                .into());
            }
            let (a, b) = (pe.max(0.0), self.p[(i, i)]);
            let q = if b > 0.0 {
                (a / b).sqrt()
            } else if a > 0.0 {
                f64::INFINITY
            } else {
                1.0
            };
            *r = r.max(q);
        }
        if !self.analytic {
            return Ok(());
        }
        if self.joint.binary_search(&k).is_ok() {
            for (from, x) in &self.cross {
                self.crossed.push(ErrorCross {
                    from: *from,
                    to: k,
                    cov: Mat::from_fn(md, md, |i, j| x[(e0 + i, j)]),
                });
            }
            let c = Dense::from_fn(e0 + md, md, |i, j| self.cov[(i, e0 + j)]);
            self.cross.push((k, c));
        }
        if sink.wants_moments(k) {
            sink.moments(FilterMoments {
                step: k,
                error_mean: self.mean[e0..].to_vec(),
                error_cov: Mat::from_fn(md, md, |i, j| self.cov[(e0 + i, e0 + j)]),
                reported: self.p.to_mat(),
                innovation,
            });
        }
        Ok(())
    }

    /// The update at epoch k, when it is a measurement epoch.
    fn update(&mut self, k: usize, sink: &mut dyn WalkSink) -> Result<Option<Innovation>, Error> {
        if !(self.updates && k.is_multiple_of(self.measurement_every)) {
            return Ok(None);
        }
        let design = self.design;
        let md = design.m_d();
        let h_hat = &self.h_hat;
        let mut s = congruence(h_hat, &self.p);
        add(&mut s, &self.r_hat);
        s.symmetrize();
        let s_inv = spd_inverse(&s.to_mat()).ok_or_else(|| {
            NumericalError::new(
                format!("filter {:?} at step {k}", design.name),
                "the innovation covariance S = Ĥ P̂ Ĥᵀ + R̂ is not positive definite",
            )
        })?;
        let gain = mm(&mm(&self.p, &self.h_hat_t), &dense(&s_inv));
        sink.gain(k, &gain.to_mat());
        let mut a = Dense::identity(md);
        a.axpy(-1.0, &mm(&gain, h_hat));
        // The filter's own covariance, Joseph form.
        let mut p_new = congruence(&a, &self.p);
        add(&mut p_new, &congruence(&gain, &self.r_hat));
        p_new.symmetrize();
        self.p = p_new;
        if !self.analytic {
            return Ok(None);
        }
        let (nx, nz) = (self.nx, self.nx + md);
        // ν = G x + Ĥ e + v with G = H − ĤT (its moments from the prior): [G, Ĥ] over z; a
        // z without x has G = 0 exactly.
        let nu_map = Dense::from_fn(h_hat.rows(), nz, |i, j| {
            if j < nx {
                self.g_meas[(i, j)]
            } else {
                h_hat[(i, j - nx)]
            }
        });
        let nu_mean = mv(&nu_map, &self.mean);
        let mut nu_cov = congruence(&nu_map, &self.cov);
        add(&mut nu_cov, &self.r_true);
        nu_cov.symmetrize();
        // e⁺ = E x + A e − K v, E = K(ĤT − H) = −K G: z ← [[I, 0], [E, A]] z.
        let e_map = mm(&gain, &self.g_meas);
        let u = Dense::from_fn(nz, nz, |i, j| match (i < nx, j < nx) {
            (true, _) => f64::from(u8::from(i == j)),
            (false, true) => -e_map[(i - nx, j)],
            (false, false) => a[(i - nx, j - nx)],
        });
        self.mean = mv(&u, &self.mean);
        let mut cov = congruence(&u, &self.cov);
        let krk = congruence(&gain, &self.r_true);
        for i in 0..md {
            for j in 0..md {
                cov[(nx + i, nx + j)] += krk[(i, j)];
            }
        }
        cov.symmetrize();
        self.cov = cov;
        for (_, x) in &mut self.cross {
            *x = mm(&u, x);
        }
        Ok(Some(Innovation {
            reported: s.to_mat(),
            actual_mean: nu_mean,
            actual_cov: nu_cov.to_mat(),
        }))
    }

    /// The truth's step k: from `seg` when it holds it, else from the walk's own discretization.
    fn truth_step(&mut self, k: usize, seg: Option<&Segment>) -> Result<StepMats, Error> {
        if let Some(seg) = seg.filter(|s| (s.k0()..s.k1()).contains(&k)) {
            return Ok(StepMats::of(seg.step(k), seg.n()));
        }
        if self.truth_side.is_none() {
            self.truth_side = Some(Side::new(self.truth, &self.grid)?);
        }
        self.truth_side.as_mut().expect("just set").step(k)
    }

    /// The prediction over step k (epoch k → k + 1).
    fn predict(
        &mut self,
        k: usize,
        truth: Option<&Segment>,
        sink: &mut dyn WalkSink,
    ) -> Result<(), Error> {
        let StepMats {
            phi: phi_h,
            qd: qd_h,
            input: gu_h,
        } = match self.design_side {
            DesignSide::Truth => self.truth_step(k, truth)?,
            _ => self.design_side.step(k)?,
        };
        sink.design_step(k, phi_h.data(), gu_h.as_deref());
        self.map_hat.fill(&phi_h);
        self.map_hat
            .congruence(&self.p, &mut self.scratch, &mut self.scratch_p);
        std::mem::swap(&mut self.p, &mut self.scratch_p);
        add(&mut self.p, &qd_h);
        self.p.symmetrize();
        if !self.analytic {
            return Ok(());
        }
        if !self.couples {
            // z = e, the matched filter: Φ̂, Q̂d and Γ̂û are the truth's step, T = I, D = 0.
            let mut mean = self.map_hat.apply(&self.mean);
            // + TΓu − Γ̂û: the same input added and taken away, in the coupled walk's order of
            // operations (zero but for rounding; kept so that μ_e rounds as it always has).
            if let Some(g) = &gu_h {
                mean.iter_mut().zip(g).for_each(|(x, g)| *x += g);
                mean.iter_mut().zip(g).for_each(|(x, g)| *x -= g);
            }
            self.mean = mean;
            self.map_hat
                .congruence(&self.cov, &mut self.scratch, &mut self.scratch2);
            std::mem::swap(&mut self.cov, &mut self.scratch2);
            add(&mut self.cov, &qd_h);
            self.cov.symmetrize();
            for (_, x) in &mut self.cross {
                self.map_hat.left(x, &mut self.scratch);
                std::mem::swap(x, &mut self.scratch);
            }
            return Ok(());
        }
        let StepMats { phi, qd, input: gu } = self.truth_step(k, truth)?;
        let tm = &self.tm;
        let n = phi.rows();
        let md = self.design.m_d();
        // T·A: copies of rows when T selects.
        let sel = self.select.as_deref();
        let t_rows = |a: &Dense| match sel {
            Some(sel) => Dense::from_fn(md, a.cols(), |i, j| a[(sel[i], j)]),
            None => mm(tm, a),
        };
        // D = TΦ − Φ̂T.
        let d = {
            let mut d = t_rows(&phi);
            let pt = match sel {
                Some(sel) => {
                    let mut pt = Dense::zeros(md, n);
                    for a in 0..md {
                        for (b, &j) in sel.iter().enumerate() {
                            pt[(a, j)] += phi_h[(a, b)];
                        }
                    }
                    pt
                }
                None => mm(&phi_h, tm),
            };
            d.axpy(-1.0, &pt);
            d
        };
        // z ← [[Φ, 0], [D, Φ̂]] z + [Γu; TΓu − Γ̂û] + [w; Tw].
        let map = &mut self.map;
        map.start(n + md);
        for i in 0..n {
            map.put(0, &phi.data()[i * n..(i + 1) * n]);
            map.end_row();
        }
        for a in 0..md {
            map.put(0, &d.data()[a * n..(a + 1) * n]);
            map.put(n, &phi_h.data()[a * md..(a + 1) * md]);
            map.end_row();
        }
        let mut mean = map.apply(&self.mean);
        if let Some(g) = &gu {
            let tg: Vec<f64> = match sel {
                Some(sel) => sel.iter().map(|&j| g[j]).collect(),
                None => mv(tm, g),
            };
            mean[..n].iter_mut().zip(g).for_each(|(x, g)| *x += g);
            mean[n..].iter_mut().zip(tg).for_each(|(x, g)| *x += g);
        }
        if let Some(g) = &gu_h {
            mean[n..].iter_mut().zip(g).for_each(|(x, g)| *x -= g);
        }
        self.mean = mean;
        map.congruence(&self.cov, &mut self.scratch, &mut self.scratch2);
        std::mem::swap(&mut self.cov, &mut self.scratch2);
        // + Cov [w; Tw] = [[Qd, QdTᵀ], [TQd, TQdTᵀ]].
        let cov = &mut self.cov;
        match sel {
            Some(sel) => {
                let src = |i: usize| if i < n { i } else { sel[i - n] };
                for i in 0..n + md {
                    for j in 0..n + md {
                        cov[(i, j)] += qd[(src(i), src(j))];
                    }
                }
            }
            None => {
                let tq = mm(tm, &qd);
                let tqt = mm_t(&tq, tm);
                for i in 0..n + md {
                    for j in 0..n + md {
                        cov[(i, j)] += match (i < n, j < n) {
                            (true, true) => qd[(i, j)],
                            (true, false) => tq[(j - n, i)],
                            (false, true) => tq[(i - n, j)],
                            (false, false) => tqt[(i - n, j - n)],
                        };
                    }
                }
            }
        }
        cov.symmetrize();
        for (_, x) in &mut self.cross {
            map.left(x, &mut self.scratch);
            std::mem::swap(x, &mut self.scratch);
        }
        Ok(())
    }
}
