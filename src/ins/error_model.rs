//! The `ins_ned` error model: F, G, Q, G·Q·Gᵀ and P0 of the 9, 15 or 21 error states,
//! linearized about a point of the true trajectory.
//!
//! Owns [`InsModel`] (a named block with its [`InsOptions`] and [`ImuSpec`]), [`NavPoint`] (what
//! the linearization needs from the trajectory at one time) and the state/noise naming.
//!
//! # States (SI units), in order, named `<name>_<suffix>`
//! `dr_n, dr_e, dr_d` (m): δr_N = (R_N + h)δL, δr_E = (R_E + h) cos L δλ, δr_D = −δh;
//! `dv_n, dv_e, dv_d` (m/s): v̂ⁿ − vⁿ; `psi_n, psi_e, psi_d` (rad): Ĉⁿ_b = (I + [ψ×])Cⁿ_b;
//! `ba_x, ba_y, ba_z` (m/s²), `bg_x, bg_y, bg_z` (rad/s): f̃ = f + b_a + w_a, ω̃ = ω + b_g + w_g;
//! with [`InsStates::ScaleFactors21`] also `sa_x, sa_y, sa_z`, `sg_x, sg_y, sg_z` (1):
//! f̃ = (I + diag s_a) f + …, ω̃ = (I + diag s_g) ω + …. Every error is estimate minus truth.
//! Noise channels (body axes): `wa_x..z` (m/s/√s), `wg_x..z` (rad/√s) and, with biases,
//! `wba_x..z`, `wbg_x..z`.
//!
//! # The model
//! F is the first-order Jacobian of the NED strapdown mechanization (L̇ = v_N/(R_N + h),
//! λ̇ = v_E/((R_E + h) cos L), ḣ = −v_D; v̇ⁿ = Cⁿ_b f − (2ω_ie + ω_en) × vⁿ + gⁿ;
//! Ċⁿ_b = Cⁿ_b[ω_ib×] − [ω_in×]Cⁿ_b) with WGS-84 radii and normal gravity, evaluated on the
//! trajectory; its blocks and their derivation are in `docs/ins.md` §3 and in [`InsModel::f`].

use faer::Mat;

use crate::error::InputError;

use super::geodesy::{self, v3};
use super::imu::ImuSpec;
use super::trajectory::{Sample, Trajectory, body_rate_from_euler_rates};

/// Which error states the block has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InsStates {
    /// The 9 navigation states (position, velocity, attitude), for filter designs.
    Nav9,
    /// Navigation and the accelerometer and gyro biases (15).
    Biases15,
    /// As `Biases15` plus accelerometer and gyro scale factors as random constants (21).
    ScaleFactors21,
}

impl InsStates {
    /// Number of states.
    pub fn n(self) -> usize {
        match self {
            InsStates::Nav9 => 9,
            InsStates::Biases15 => 15,
            InsStates::ScaleFactors21 => 21,
        }
    }

    /// Number of noise channels (w_a, w_g; and w_ba, w_bg with biases).
    pub fn p(self) -> usize {
        match self {
            InsStates::Nav9 => 6,
            _ => 12,
        }
    }

    /// `<block>_<suffix>` for every state, in order.
    pub fn state_names(self, block: &str) -> Vec<String> {
        NAV_SUFFIXES
            .iter()
            .chain(SENSOR_SUFFIXES.iter())
            .take(self.n())
            .map(|s| format!("{block}_{s}"))
            .collect()
    }

    /// The SI unit of every state (`m`, `m/s`, `rad`, `m/s^2`, `rad/s`, `1`).
    pub fn state_units(self) -> Vec<&'static str> {
        STATE_UNITS[..self.n()].to_vec()
    }
}

/// Options of the block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsOptions {
    /// Which error states the block carries (9, 15 or 21).
    pub states: InsStates,
    /// Earth rate Ω in the kinematics (Coriolis, ω_ie in ψ̇, ω_ib); default WGS-84's. 0 gives the
    /// non-rotating Earth of the textbook closed forms. Normal gravity keeps its WGS-84 form.
    pub earth_rate_rps: f64,
}

impl Default for InsOptions {
    fn default() -> Self {
        InsOptions {
            states: InsStates::Biases15,
            earth_rate_rps: geodesy::EARTH_RATE_RPS,
        }
    }
}

/// The true navigation state the model is linearized about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavPoint {
    /// Geodetic latitude L (rad).
    pub lat_rad: f64,
    /// Height h (m).
    pub h_m: f64,
    /// vⁿ (m/s).
    pub v_ned: [f64; 3],
    /// Cⁿ_b, body to NED.
    pub c_nb: [[f64; 3]; 3],
    /// Specific force resolved in NED, fⁿ = Cⁿ_b f^b (m/s²).
    pub f_ned: [f64; 3],
    /// Body angular rate ω_ib^b (rad/s); used only by the scale-factor states.
    pub omega_ib_b: [f64; 3],
}

impl NavPoint {
    /// The point of a trajectory sample, with the Euler-angle rates [roll̇, pitcḣ, yaẇ] of the
    /// trajectory at that time: ω_ib^b = Cᵇ_n(ω_ie + ω_en) + ω_nb^b(Euler rates).
    pub fn from_sample(s: &Sample, euler_rates: [f64; 3], earth_rate_rps: f64) -> NavPoint {
        let c_nb = s.c_nb();
        let w_in = v3::add(
            geodesy::earth_rate_ned(s.lat_rad, earth_rate_rps),
            geodesy::transport_rate_ned(s.lat_rad, s.h_m, s.v_ned),
        );
        let w_nb_b = body_rate_from_euler_rates(s.roll_rad, s.pitch_rad, euler_rates);
        NavPoint {
            lat_rad: s.lat_rad,
            h_m: s.h_m,
            v_ned: s.v_ned,
            c_nb,
            f_ned: s.f_ned,
            omega_ib_b: v3::add(v3::mat_t_vec(&c_nb, w_in), w_nb_b),
        }
    }
}

/// A named `ins_ned` block: options and IMU.
#[derive(Debug, Clone, PartialEq)]
pub struct InsModel {
    name: String,
    options: InsOptions,
    imu: ImuSpec,
}

const NAV_SUFFIXES: [&str; 9] = [
    "dr_n", "dr_e", "dr_d", "dv_n", "dv_e", "dv_d", "psi_n", "psi_e", "psi_d",
];
const SENSOR_SUFFIXES: [&str; 12] = [
    "ba_x", "ba_y", "ba_z", "bg_x", "bg_y", "bg_z", "sa_x", "sa_y", "sa_z", "sg_x", "sg_y", "sg_z",
];
const STATE_UNITS: [&str; 21] = [
    "m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "m/s^2", "m/s^2", "m/s^2", "rad/s",
    "rad/s", "rad/s", "1", "1", "1", "1", "1", "1",
];
const NOISE_SUFFIXES: [&str; 12] = [
    "wa_x", "wa_y", "wa_z", "wg_x", "wg_y", "wg_z", "wba_x", "wba_y", "wba_z", "wbg_x", "wbg_y",
    "wbg_z",
];
const NOISE_UNITS: [&str; 12] = [
    "m/s/√s",
    "m/s/√s",
    "m/s/√s",
    "rad/√s",
    "rad/√s",
    "rad/√s",
    "m/s^2/√s",
    "m/s^2/√s",
    "m/s^2/√s",
    "rad/s/√s",
    "rad/s/√s",
    "rad/s/√s",
];

/// First index of each state group.
const R: usize = 0;
const V: usize = 3;
const PSI: usize = 6;
const BA: usize = 9;
const BG: usize = 12;
const SA: usize = 15;
const SG: usize = 18;

impl InsModel {
    /// A block named `name` (non-empty; letters, digits and `_`), with `options` and `imu`.
    pub fn new(name: &str, options: InsOptions, imu: ImuSpec) -> Result<Self, InputError> {
        InsModel::check_name(name)?;
        if !options.earth_rate_rps.is_finite() {
            return Err(InputError::at(
                "earth_rate_rps",
                format!("must be finite, got {}", options.earth_rate_rps),
            ));
        }
        Ok(InsModel {
            name: name.to_string(),
            options,
            imu,
        })
    }

    /// Checks a block name: non-empty; letters, digits and `_` (the error's key is `name`).
    pub fn check_name(name: &str) -> Result<(), InputError> {
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(InputError::at(
                "name",
                format!("must be non-empty and use only letters, digits and '_', got {name:?}"),
            ));
        }
        Ok(())
    }

    /// The block's name (state names are prefixed with it).
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The block's options.
    pub fn options(&self) -> &InsOptions {
        &self.options
    }
    /// The IMU's error parameters, in SI units.
    pub fn imu(&self) -> &ImuSpec {
        &self.imu
    }
    /// Number of states n (9, 15 or 21).
    pub fn n(&self) -> usize {
        self.options.states.n()
    }
    /// Number of noise channels p (6 or 12).
    pub fn p(&self) -> usize {
        self.options.states.p()
    }

    /// `<name>_<suffix>` for every state, in order.
    pub fn state_names(&self) -> Vec<String> {
        self.options.states.state_names(&self.name)
    }

    /// The SI unit of every state (`m`, `m/s`, `rad`, `m/s^2`, `rad/s`, `1`).
    pub fn state_units(&self) -> Vec<&'static str> {
        self.options.states.state_units()
    }

    /// `<name>_<suffix>` for every noise channel, in the order of G's columns.
    pub fn noise_names(&self) -> Vec<String> {
        NOISE_SUFFIXES[..self.p()]
            .iter()
            .map(|s| format!("{}_{s}", self.name))
            .collect()
    }

    /// The unit of every noise channel's density √Q.
    pub fn noise_units(&self) -> Vec<&'static str> {
        NOISE_UNITS[..self.p()].to_vec()
    }

    /// The linearization point of `traj` at `t` (interpolated, with the interval's Euler
    /// rates); `None` outside the trajectory's span.
    pub fn point(&self, traj: &Trajectory, t: f64) -> Option<NavPoint> {
        let s = traj.at(t)?;
        let rates = traj.euler_rates_at(t)?;
        Some(NavPoint::from_sample(
            &s,
            rates,
            self.options.earth_rate_rps,
        ))
    }

    /// The system matrix F at `pt` (n × n, SI units).
    ///
    /// # Algorithm
    /// With ρ_N = R_N + h, ρ_E = R_E + h, R′ = dR/dL, the position error in metres is
    /// δr = T δp, δp = (δL, δλ, δh), T = diag(ρ_N, ρ_E cos L, −1) at the true position, so
    /// δṙ = T δṗ + Ṫ δp. Linearizing each mechanization equation about the truth:
    ///
    /// * F_rr = T ∂ṗ/∂p T⁻¹ + Ṫ T⁻¹, whose R′ terms cancel analytically:
    ///   row N [−v_D/ρ_N, 0, v_N/ρ_N]; row E [(v_E/ρ_N)(tan L − R_E′/ρ_E),
    ///   R_E′v_N/(ρ_Nρ_E) − v_D/ρ_E − v_N tan L/ρ_N, v_E/ρ_E]; row D 0. F_rv = I.
    /// * δv̇ = −[fⁿ×]ψ + Cⁿ_b(b_a + w_a) − [(2ω_ie + ω_en)×]δv + [v×](2δω_ie + δω_en) + δgⁿ, with
    ///   δω = (∂ω/∂L)δr_N/ρ_N − (∂ω/∂h)δr_D + (∂ω_en/∂v)δv and δgⁿ = [0, 0, γ_L δr_N/ρ_N − γ_h δr_D].
    /// * ψ̇ = −[ω_in×]ψ − δω_in + Cⁿ_b(b_g + w_g), δω_in = δω_ie + δω_en.
    /// * ∂ω_ie/∂L = Ω[−sin L, 0, −cos L]; ∂ω_en/∂L = [−v_E R_E′/ρ_E², v_N R_N′/ρ_N²,
    ///   −v_E(sec²L/ρ_E − tan L R_E′/ρ_E²)]; ∂ω_en/∂h = [−v_E/ρ_E², v_N/ρ_N², v_E tan L/ρ_E²];
    ///   ∂ω_en/∂v has the entries 1/ρ_E (N,E), −1/ρ_N (E,N), −tan L/ρ_E (D,E).
    /// * Biases: −1/τ on the diagonal (0 for τ = ∞); scale factors: F_v,sa = Cⁿ_b diag(f^b),
    ///   F_ψ,sg = Cⁿ_b diag(ω_ib^b), and 0 on their own rows.
    ///
    /// # Correctness
    /// `tests/ins.rs` compares every entry with a complex-step Jacobian of a nonlinear NED
    /// mechanization written independently there, at stationary, straight, turning and generic
    /// points (≤ 1e-7 relative asked, ≤ 2.4e-13 measured), and checks the zero pattern. Singular at the
    /// poles (cos L = 0), which the trajectory validation excludes.
    pub fn f(&self, pt: &NavPoint) -> Mat<f64> {
        let n = self.n();
        let mut f = Mat::<f64>::zeros(n, n);
        let lat = pt.lat_rad;
        let h = pt.h_m;
        let [vn, ve, vd] = pt.v_ned;
        let rad = geodesy::radii(lat);
        let (rho_n, rho_e) = (rad.meridian_m + h, rad.transverse_m + h);
        let (drn, dre) = (rad.d_meridian_dlat, rad.d_transverse_dlat);
        let (s, c) = lat.sin_cos();
        let t = lat.tan();
        let sec2 = 1.0 / (c * c);
        let om = self.options.earth_rate_rps;
        let grav = geodesy::gravity(lat, h);

        let w_ie = geodesy::earth_rate_ned(lat, om);
        let w_en = [ve / rho_e, -vn / rho_n, -ve * t / rho_e];
        let dwie_dl = [-om * s, 0.0, -om * c];
        let dwen_dl = [
            -ve * dre / (rho_e * rho_e),
            vn * drn / (rho_n * rho_n),
            -ve * (sec2 / rho_e - t * dre / (rho_e * rho_e)),
        ];
        let dwen_dh = [
            -ve / (rho_e * rho_e),
            vn / (rho_n * rho_n),
            ve * t / (rho_e * rho_e),
        ];
        // ∂ω_en/∂v (3×3).
        let mut dwen_dv = [[0.0; 3]; 3];
        dwen_dv[0][1] = 1.0 / rho_e;
        dwen_dv[1][0] = -1.0 / rho_n;
        dwen_dv[2][1] = -t / rho_e;

        // Position rows.
        f[(R, R)] = -vd / rho_n;
        f[(R, R + 2)] = vn / rho_n;
        f[(R + 1, R)] = (ve / rho_n) * (t - dre / rho_e);
        f[(R + 1, R + 1)] = dre * vn / (rho_n * rho_e) - vd / rho_e - vn * t / rho_n;
        f[(R + 1, R + 2)] = ve / rho_e;
        for i in 0..3 {
            f[(R + i, V + i)] = 1.0;
        }

        // Velocity rows.
        let vx = v3::skew(pt.v_ned);
        let col_l = v3::mat_vec(&vx, v3::add(v3::scale(2.0, dwie_dl), dwen_dl));
        let col_h = v3::mat_vec(&vx, dwen_dh);
        for i in 0..3 {
            f[(V + i, R)] = col_l[i] / rho_n;
            f[(V + i, R + 2)] = -col_h[i];
        }
        f[(V + 2, R)] += grav.d_gamma_dlat / rho_n;
        f[(V + 2, R + 2)] -= grav.d_gamma_dh;
        let w2 = v3::skew(v3::add(v3::scale(2.0, w_ie), w_en));
        let vm = v3::mat_mul(&vx, &dwen_dv);
        let fx = v3::skew(pt.f_ned);
        for i in 0..3 {
            for j in 0..3 {
                f[(V + i, V + j)] = -w2[i][j] + vm[i][j];
                f[(V + i, PSI + j)] = -fx[i][j];
            }
        }

        // Attitude rows.
        let win = v3::skew(v3::add(w_ie, w_en));
        for i in 0..3 {
            f[(PSI + i, R)] = -(dwie_dl[i] + dwen_dl[i]) / rho_n;
            f[(PSI + i, R + 2)] = dwen_dh[i];
            for j in 0..3 {
                f[(PSI + i, V + j)] = -dwen_dv[i][j];
                f[(PSI + i, PSI + j)] = -win[i][j];
            }
        }

        if n > 9 {
            let cnb = &pt.c_nb;
            for i in 0..3 {
                for j in 0..3 {
                    f[(V + i, BA + j)] = cnb[i][j];
                    f[(PSI + i, BG + j)] = cnb[i][j];
                }
                f[(BA + i, BA + i)] = -self.imu.accel[i].bias.beta();
                f[(BG + i, BG + i)] = -self.imu.gyro[i].bias.beta();
            }
        }
        if n > 15 {
            let f_b = v3::mat_t_vec(&pt.c_nb, pt.f_ned);
            for i in 0..3 {
                for j in 0..3 {
                    f[(V + i, SA + j)] = pt.c_nb[i][j] * f_b[j];
                    f[(PSI + i, SG + j)] = pt.c_nb[i][j] * pt.omega_ib_b[j];
                }
            }
        }
        f
    }

    /// The noise input matrix G at `pt` (n × p): Cⁿ_b from w_a into δv and from w_g into ψ,
    /// the identity from w_ba, w_bg into the biases.
    pub fn g(&self, pt: &NavPoint) -> Mat<f64> {
        let (n, p) = (self.n(), self.p());
        let mut g = Mat::<f64>::zeros(n, p);
        for i in 0..3 {
            for j in 0..3 {
                g[(V + i, j)] = pt.c_nb[i][j];
                g[(PSI + i, 3 + j)] = pt.c_nb[i][j];
            }
            if p > 6 {
                g[(BA + i, 6 + i)] = 1.0;
                g[(BG + i, 9 + i)] = 1.0;
            }
        }
        g
    }

    /// The PSD Q of the noise channels (p × p, diagonal): √Q of each axis squared, and the
    /// biases' 2σ²/τ or random-walk density².
    pub fn q(&self) -> Mat<f64> {
        let p = self.p();
        let mut q = Mat::<f64>::zeros(p, p);
        for i in 0..3 {
            q[(i, i)] = self.imu.accel[i].noise_density.powi(2);
            q[(3 + i, 3 + i)] = self.imu.gyro[i].noise_density.powi(2);
            if p > 6 {
                q[(6 + i, 6 + i)] = self.imu.accel[i].bias.psd();
                q[(9 + i, 9 + i)] = self.imu.gyro[i].bias.psd();
            }
        }
        q
    }

    /// G·Q·Gᵀ at `pt` (n × n), exactly symmetric, with exact zeros off the driven blocks.
    ///
    /// # Algorithm
    /// Block by block: Cⁿ_b diag(Q_a) Cᵇ_n on δv, Cⁿ_b diag(Q_g) Cᵇ_n on ψ, diag(Q_ba), diag(Q_bg)
    /// on the biases; each entry summed in a fixed order and mirrored. When the three axes of a
    /// triad have the same density the block is Q·I whatever the attitude (up to rounding); when
    /// they differ it turns with Cⁿ_b.
    pub fn gqgt(&self, pt: &NavPoint) -> Mat<f64> {
        let n = self.n();
        let q = self.q();
        let mut w = Mat::<f64>::zeros(n, n);
        let c = &pt.c_nb;
        for (row0, q0) in [(V, 0), (PSI, 3)] {
            for i in 0..3 {
                for j in 0..=i {
                    let x: f64 = (0..3)
                        .map(|k| c[i][k] * q[(q0 + k, q0 + k)] * c[j][k])
                        .sum();
                    w[(row0 + i, row0 + j)] = x;
                    w[(row0 + j, row0 + i)] = x;
                }
            }
        }
        if n > 9 {
            for i in 0..3 {
                w[(BA + i, BA + i)] = q[(6 + i, 6 + i)];
                w[(BG + i, BG + i)] = q[(9 + i, 9 + i)];
            }
        }
        w
    }

    /// P0 (n × n, diagonal): the navigation states' σ² from `nav_sigma` (SI, in state order),
    /// the biases' turn-on σ², the scale factors' σ².
    pub fn p0(&self, nav_sigma: &[f64; 9]) -> Mat<f64> {
        let n = self.n();
        let mut p = Mat::<f64>::zeros(n, n);
        for (i, s) in nav_sigma.iter().enumerate() {
            p[(i, i)] = s * s;
        }
        if n > 9 {
            for i in 0..3 {
                p[(BA + i, BA + i)] = self.imu.accel[i].turn_on_sigma.powi(2);
                p[(BG + i, BG + i)] = self.imu.gyro[i].turn_on_sigma.powi(2);
            }
        }
        if n > 15 {
            for i in 0..3 {
                p[(SA + i, SA + i)] = self.imu.accel[i].scale_factor_sigma.powi(2);
                p[(SG + i, SG + i)] = self.imu.gyro[i].scale_factor_sigma.powi(2);
            }
        }
        p
    }
}
