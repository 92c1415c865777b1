//! The `ins_ned` block as a piece of a linear model: an [`InsModel`] flown along its
//! [`Trajectory`] becomes [`ModelParts`] that the scenario appends to the rest of the model.
//!
//! Owns the split of F(t) into its constant part F0 and its time-varying entries, and of the
//! noise input W(t) = G(t) Q G(t)ᵀ into W(0) = G(0) Q G(0)ᵀ and the entries W(t) − W(0) of an
//! attitude-dependent noise (`docs/ins.md` §7). Every varying entry is one index of a single
//! shared [`ProfileSource`] that evaluates the linearization point, F and W once per time asked
//! (per thread), so a step of a 15-state block costs one trajectory lookup, not a hundred.
//!
//! It does not read keys or files (the scenario builder does) and does not discretize.

use std::sync::Arc;

use faer::Mat;

use crate::error::InputError;
use crate::model::{ModelParts, Profile, ProfileSource, SharedProfile, StateInfo, VaryingEntry};

use super::error_model::{InsModel, NavPoint};
use super::trajectory::Trajectory;

/// F(t) and W(t) − W(0) of one block along its trajectory, entry by entry.
#[derive(Debug)]
struct InsSource {
    model: InsModel,
    trajectory: Trajectory,
    /// (row, col) of each varying F entry, in source order.
    f_entries: Vec<(usize, usize)>,
    /// (row, col), row ≤ col, of each varying W entry, after the F entries.
    w_entries: Vec<(usize, usize)>,
    /// W(0) at each of `w_entries`.
    w0: Vec<f64>,
}

impl InsSource {
    /// The linearization point at `t`, t clamped into the trajectory's span (the scenario
    /// checks that the span covers its own; a sub-step evaluation may round past the end).
    fn point(&self, t: f64) -> NavPoint {
        let t = t.clamp(self.trajectory.start_s(), self.trajectory.end_s());
        self.model
            .point(&self.trajectory, t)
            .expect("a time inside the trajectory's span has a point")
    }
}

impl ProfileSource for InsSource {
    fn len(&self) -> usize {
        self.f_entries.len() + self.w_entries.len()
    }

    fn eval_all(&self, t: f64, out: &mut [f64]) {
        let pt = self.point(t);
        let f = self.model.f(&pt);
        let nf = self.f_entries.len();
        for (o, &(i, j)) in out[..nf].iter_mut().zip(&self.f_entries) {
            *o = f[(i, j)];
        }
        if !self.w_entries.is_empty() {
            let w = self.model.gqgt(&pt);
            for ((o, &(i, j)), w0) in out[nf..].iter_mut().zip(&self.w_entries).zip(&self.w0) {
                *o = w[(i, j)] - w0;
            }
        }
    }
}

/// Two linearization points with nothing in common, so that an entry of F that depends on the
/// point at all differs between them.
fn generic_points() -> [NavPoint; 2] {
    let c = |r: f64, p: f64, y: f64| super::trajectory::dcm_from_euler(r, p, y);
    [
        NavPoint {
            lat_rad: 0.71,
            h_m: 1234.5,
            v_ned: [61.3, -27.9, 3.7],
            c_nb: c(0.13, -0.21, 0.37),
            f_ned: [0.83, -1.27, -9.61],
            omega_ib_b: [0.011, -0.023, 0.047],
        },
        NavPoint {
            lat_rad: -0.37,
            h_m: 87.25,
            v_ned: [-12.1, 45.6, -1.9],
            c_nb: c(-0.42, 0.17, 2.11),
            f_ned: [-0.41, 0.66, -10.1],
            omega_ib_b: [-0.031, 0.017, -0.009],
        },
    ]
}

/// Whether every row of the trajectory is the same navigation state (only t differs): then F
/// and W are constant and the block is time-invariant.
fn is_stationary(traj: &Trajectory) -> bool {
    let s = traj.samples();
    let same = |a: &super::trajectory::Sample, b: &super::trajectory::Sample| {
        a.lat_rad == b.lat_rad
            && a.lon_rad == b.lon_rad
            && a.h_m == b.h_m
            && a.v_ned == b.v_ned
            && a.roll_rad == b.roll_rad
            && a.pitch_rad == b.pitch_rad
            && a.yaw_rad == b.yaw_rad
            && a.f_ned == b.f_ned
    };
    s.iter().all(|x| same(x, &s[0]))
}

/// The block's model parts: states `<name>_dr_n …` with their SI units, noise channels, F0 with
/// the varying entries of F(t), G(0), Q, the W(t) − W(0) entries of an attitude-dependent
/// noise, P0 from `nav_sigma` (σ of the 9 navigation states, SI, in state order) and the IMU's
/// turn-on σ, and a zero initial mean.
///
/// # Algorithm
/// F at two generic linearization points classifies every entry: equal at both → constant
/// (the identity of δṙ = δv, the biases' −1/τ), kept in F0; different → varying, an entry of
/// the shared source; zero at both → structurally zero. A trajectory whose rows are all the same
/// state has no varying entries (F = F(0)). A triad whose three axes have the same noise density
/// has W = Q·I whatever the attitude, so only a triad with different axes, on a trajectory that
/// moves, adds W entries (its 3×3 block's upper triangle).
///
/// The trajectory must cover t = 0 ([`Trajectory::require_covers`]).
pub fn model_parts(
    model: InsModel,
    trajectory: Trajectory,
    nav_sigma: &[f64; 9],
) -> Result<ModelParts, InputError> {
    let n = model.n();
    let pt0 = model
        .point(&trajectory, 0.0)
        .ok_or_else(|| InputError::at("trajectory", "does not cover t = 0"))?;
    let f_at0 = model.f(&pt0);
    let g = model.g(&pt0);
    let q = model.q();
    let p0 = model.p0(nav_sigma);
    let states = model
        .state_names()
        .into_iter()
        .zip(model.state_units())
        .map(|(name, unit)| StateInfo {
            name,
            unit: unit.to_string(),
        })
        .collect();
    let noise_names = model.noise_names();

    let mut f0 = Mat::<f64>::zeros(n, n);
    let mut f_entries = Vec::new();
    let mut w_entries = Vec::new();
    if is_stationary(&trajectory) {
        f0 = f_at0;
    } else {
        let [a, b] = generic_points().map(|p| model.f(&p));
        for i in 0..n {
            for j in 0..n {
                if a[(i, j)] == b[(i, j)] {
                    f0[(i, j)] = a[(i, j)];
                } else {
                    f_entries.push((i, j));
                }
            }
        }
        let imu = model.imu();
        for (row0, axes) in [
            (3, imu.accel.map(|a| a.noise_density)),
            (6, imu.gyro.map(|a| a.noise_density)),
        ] {
            if axes[0] != axes[1] || axes[0] != axes[2] {
                for i in 0..3 {
                    for j in i..3 {
                        w_entries.push((row0 + i, row0 + j));
                    }
                }
            }
        }
    }
    let w_at0 = model.gqgt(&pt0);
    let w0 = w_entries.iter().map(|&(i, j)| w_at0[(i, j)]).collect();
    let nf = f_entries.len();
    let source = Arc::new(InsSource {
        model,
        trajectory,
        f_entries: f_entries.clone(),
        w_entries: w_entries.clone(),
        w0,
    });
    let entry = |k: usize, (row, col): (usize, usize)| VaryingEntry {
        row,
        col,
        scale: 1.0,
        profile: Profile::Shared(SharedProfile {
            source: source.clone() as Arc<dyn ProfileSource>,
            index: k,
        }),
    };
    let f_varying = f_entries
        .iter()
        .enumerate()
        .map(|(k, &e)| entry(k, e))
        .collect();
    let w_varying = w_entries
        .iter()
        .enumerate()
        .map(|(k, &e)| entry(nf + k, e))
        .collect();
    Ok(ModelParts {
        states,
        noise_names,
        measurement_names: vec![],
        f: f0,
        f_varying,
        w_varying,
        g,
        q,
        h: None,
        r: None,
        p0,
        x0_mean: vec![0.0; n],
        input: None,
    })
}
