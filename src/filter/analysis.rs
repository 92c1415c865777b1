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
use crate::discrete::{Discretizer, QdMethod, Segment};
use crate::error::{Error, NumericalError};
use crate::linalg::{matmul, sandwich, symmetrize};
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
    phi: Mat<f64>,
    qd: Mat<f64>,
    input: Option<Vec<f64>>,
}

/// The discretization of one side, a segment at a time.
struct Side<'m> {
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
        let n = self.disc.n();
        let mat = |v: &[f64]| Mat::from_fn(n, n, |i, j| v[i * n + j]);
        Ok(StepMats {
            phi: mat(s.phi),
            qd: mat(s.qd),
            input: s.input.map(<[f64]>::to_vec),
        })
    }
}

/// The design's dynamics step by step.
enum DesignSide<'m> {
    Continuous(Box<Side<'m>>),
    Discrete(Mat<f64>, Mat<f64>),
}

impl DesignSide<'_> {
    fn step(&mut self, k: usize) -> Result<StepMats, Error> {
        match self {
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
fn mv(a: &Mat<f64>, v: &[f64]) -> Vec<f64> {
    (0..a.nrows())
        .map(|i| (0..a.ncols()).map(|j| a[(i, j)] * v[j]).sum())
        .collect()
}

fn t(a: &Mat<f64>) -> Mat<f64> {
    a.transpose().to_owned()
}

fn mm(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    matmul(a.as_ref(), b.as_ref())
}

/// A X Aᵀ (X symmetric), exactly symmetric.
fn congruence(a: &Mat<f64>, x: &Mat<f64>) -> Mat<f64> {
    sandwich(a.as_ref(), x.as_ref())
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
    let mut inv = mm(&t(&li), &li);
    symmetrize(&mut inv);
    Some(inv)
}

/// The truth's H rows of the processed channels and its R on them.
fn truth_channels(truth: &LinearModel, design: &FilterDesign) -> (Mat<f64>, Mat<f64>) {
    let (n, c) = (truth.n(), design.channels.len());
    let h = truth.h().cloned().unwrap_or_else(|| Mat::zeros(0, n));
    let r = truth.r().cloned().unwrap_or_else(|| Mat::zeros(0, 0));
    let ch = &design.channels;
    (
        Mat::from_fn(c, n, |i, j| h[(ch[i], j)]),
        Mat::from_fn(c, c, |i, j| r[(ch[i], ch[j])]),
    )
}

/// Walks the filter `design` against `truth` on `grid` (measurements every
/// `measurement_every` steps, step 0 included) and calls `visit` at every step `record` picks.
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
///
/// A matched filter has D = 0 and E = 0 exactly, so its C_ee follows the same operations as P̂.
/// Every covariance is symmetrized after each step.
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
    let md = design.m_d();
    let steps = grid.steps();
    let mut truth_side = Side::new(truth, grid)?;
    let mut design_side = match &design.dynamics {
        DesignDynamics::Continuous(m) => DesignSide::Continuous(Box::new(Side::new(m, grid)?)),
        DesignDynamics::Discrete { phi, qd, .. } => DesignSide::Discrete(phi.clone(), qd.clone()),
    };
    let (h_true, r_true) = truth_channels(truth, design);
    let tm = &design.t;
    let tt = t(tm);
    let updates = !design.channels.is_empty() && measurement_every > 0;
    let h_hat = &design.h;
    let h_hat_t = t(h_hat);
    // H − Ĥ T: what the filter's measurement model gets wrong (zero when it is right).
    let g_meas = {
        let mut g = h_true.clone();
        g -= &mm(h_hat, tm);
        g
    };

    let mut mx = truth.x0_mean().to_vec();
    let mut me: Vec<f64> = mv(tm, &mx)
        .iter()
        .zip(design.x0_mean())
        .map(|(a, b)| a - b)
        .collect();
    let mut cxx = truth.p0().clone();
    let mut cxe = mm(&cxx, &tt);
    let mut cee = congruence(tm, &cxx);
    let mut p = design.p0().clone();
    let mut ratio = vec![0.0f64; md];

    for k in 0..=steps {
        let mut innovation = None;
        if updates && k % measurement_every == 0 {
            let mut s = congruence(h_hat, &p);
            s += &design.r;
            symmetrize(&mut s);
            let s_inv = spd_inverse(&s).ok_or_else(|| {
                NumericalError::new(
                    format!("filter {:?} at step {k}", design.name),
                    "the innovation covariance S = Ĥ P̂ Ĥᵀ + R̂ is not positive definite",
                )
            })?;
            let gain = mm(&mm(&p, &h_hat_t), &s_inv);
            let mut a = Mat::<f64>::identity(md, md);
            a -= &mm(&gain, h_hat);
            // E = K(ĤT − H) = −K G.
            let mut e_map = mm(&gain, &g_meas);
            e_map *= faer::Scale(-1.0);
            // The innovation's actual moments, from the prior.
            let nu_mean: Vec<f64> = mv(&g_meas, &mx)
                .iter()
                .zip(mv(h_hat, &me))
                .map(|(a, b)| a + b)
                .collect();
            let cross = mm(&mm(&g_meas, &cxe), &h_hat_t);
            let mut nu_cov = congruence(&g_meas, &cxx);
            nu_cov += &cross;
            nu_cov += &t(&cross);
            nu_cov += &congruence(h_hat, &cee);
            nu_cov += &r_true;
            symmetrize(&mut nu_cov);
            innovation = Some(Innovation {
                reported: s,
                actual_mean: nu_mean,
                actual_cov: nu_cov,
            });
            // The error.
            me = mv(&e_map, &mx)
                .iter()
                .zip(mv(&a, &me))
                .map(|(x, y)| x + y)
                .collect();
            let e_cxe_at = mm(&mm(&e_map, &cxe), &t(&a));
            let mut cee_new = congruence(&e_map, &cxx);
            cee_new += &e_cxe_at;
            cee_new += &t(&e_cxe_at);
            cee_new += &congruence(&a, &cee);
            cee_new += &congruence(&gain, &r_true);
            symmetrize(&mut cee_new);
            let mut cxe_new = mm(&cxx, &t(&e_map));
            cxe_new += &mm(&cxe, &t(&a));
            cxe = cxe_new;
            cee = cee_new;
            // The filter's own covariance, Joseph form.
            let mut p_new = congruence(&a, &p);
            p_new += &congruence(&gain, &design.r);
            symmetrize(&mut p_new);
            p = p_new;
        }
        for (i, r) in ratio.iter_mut().enumerate() {
            if !(cee[(i, i)].is_finite() && p[(i, i)].is_finite()) {
                return Err(NumericalError::new(
                    format!("filter {:?} at step {k}", design.name),
                    "its error covariance is not finite (the filter or the truth diverges in double precision)",
                )
                .into());
            }
            let (a, b) = (cee[(i, i)].max(0.0), p[(i, i)]);
            let q = if b > 0.0 {
                (a / b).sqrt()
            } else if a > 0.0 {
                f64::INFINITY
            } else {
                1.0
            };
            *r = r.max(q);
        }
        if record(k) {
            visit(FilterMoments {
                step: k,
                error_mean: me.clone(),
                error_cov: cee.clone(),
                reported: p.clone(),
                innovation,
            });
        }
        if k == steps {
            break;
        }
        // Predict k → k + 1.
        let StepMats { phi, qd, input: gu } = truth_side.step(k)?;
        let StepMats {
            phi: phi_h,
            qd: qd_h,
            input: gu_h,
        } = design_side.step(k)?;
        let d = {
            let mut d = mm(tm, &phi);
            d -= &mm(&phi_h, tm);
            d
        };
        let mut me_new: Vec<f64> = mv(&d, &mx)
            .iter()
            .zip(mv(&phi_h, &me))
            .map(|(a, b)| a + b)
            .collect();
        if let Some(g) = &gu {
            me_new.iter_mut().zip(mv(tm, g)).for_each(|(x, g)| *x += g);
        }
        if let Some(g) = &gu_h {
            me_new.iter_mut().zip(g).for_each(|(x, g)| *x -= g);
        }
        me = me_new;
        mx = mv(&phi, &mx);
        if let Some(g) = &gu {
            mx.iter_mut().zip(g).for_each(|(x, g)| *x += g);
        }
        let d_cxe_pht = mm(&mm(&d, &cxe), &t(&phi_h));
        let mut cee_new = congruence(&d, &cxx);
        cee_new += &d_cxe_pht;
        cee_new += &t(&d_cxe_pht);
        cee_new += &congruence(&phi_h, &cee);
        cee_new += &congruence(tm, &qd);
        symmetrize(&mut cee_new);
        let mut cxe_new = mm(&mm(&phi, &cxx), &t(&d));
        cxe_new += &mm(&mm(&phi, &cxe), &t(&phi_h));
        cxe_new += &mm(&qd, &tt);
        let mut cxx_new = congruence(&phi, &cxx);
        cxx_new += &qd;
        symmetrize(&mut cxx_new);
        cxx = cxx_new;
        cxe = cxe_new;
        cee = cee_new;
        let mut p_new = congruence(&phi_h, &p);
        p_new += &qd_h;
        symmetrize(&mut p_new);
        p = p_new;
    }
    Ok(AnalysisSummary {
        max_sigma_ratio: ratio,
    })
}
