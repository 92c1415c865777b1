//! The `ins_ned` error model (`src/ins`, `docs/ins.md`): F and G·Q·Gᵀ against a complex-step
//! Jacobian of a nonlinear NED mechanization written here independently; closed forms
//! (stationary eigenvalues, single-channel responses, the Schuler scenario, σ(t) of a bias);
//! trajectory generators, interpolation and CSV; IMU datasheet conversion; bad input.

use std::f64::consts::PI;
use std::ops::{Add, Div, Mul, Neg, Sub};

use faer::Mat;
use truthsim::ins::geodesy;
use truthsim::ins::trajectory::dcm_from_euler;
use truthsim::ins::{
    AngleUnit, Builtin, ImuDatasheet, ImuSpec, InsModel, InsOptions, InsStates, NavPoint, Origin,
    Quantity, Sample, SensorDatasheet, Stationary, Straight, Trajectory, Turn, TurnSize,
};
use truthsim::linalg::expm;

// ---------------------------------------------------------------------------------------------
// A small complex number type for the complex-step derivative.

#[derive(Debug, Clone, Copy, PartialEq)]
struct C {
    re: f64,
    im: f64,
}

fn c(re: f64) -> C {
    C { re, im: 0.0 }
}

impl Add for C {
    type Output = C;
    fn add(self, o: C) -> C {
        C {
            re: self.re + o.re,
            im: self.im + o.im,
        }
    }
}
impl Sub for C {
    type Output = C;
    fn sub(self, o: C) -> C {
        C {
            re: self.re - o.re,
            im: self.im - o.im,
        }
    }
}
impl Mul for C {
    type Output = C;
    fn mul(self, o: C) -> C {
        C {
            re: self.re * o.re - self.im * o.im,
            im: self.re * o.im + self.im * o.re,
        }
    }
}
impl Div for C {
    type Output = C;
    fn div(self, o: C) -> C {
        let d = o.re * o.re + o.im * o.im;
        C {
            re: (self.re * o.re + self.im * o.im) / d,
            im: (self.im * o.re - self.re * o.im) / d,
        }
    }
}
impl Neg for C {
    type Output = C;
    fn neg(self) -> C {
        C {
            re: -self.re,
            im: -self.im,
        }
    }
}
impl Mul<C> for f64 {
    type Output = C;
    fn mul(self, o: C) -> C {
        C {
            re: self * o.re,
            im: self * o.im,
        }
    }
}
impl C {
    fn sin(self) -> C {
        C {
            re: self.re.sin() * self.im.cosh(),
            im: self.re.cos() * self.im.sinh(),
        }
    }
    fn cos(self) -> C {
        C {
            re: self.re.cos() * self.im.cosh(),
            im: -self.re.sin() * self.im.sinh(),
        }
    }
    /// Principal square root for re > 0 (all that is needed here), without cancellation.
    fn sqrt(self) -> C {
        assert!(self.re > 0.0);
        let m = (self.re * self.re + self.im * self.im).sqrt();
        let u = ((m + self.re) / 2.0).sqrt();
        C {
            re: u,
            im: self.im / (2.0 * u),
        }
    }
    fn powi(self, k: u32) -> C {
        (0..k).fold(c(1.0), |a, _| a * self)
    }
}

type V3 = [C; 3];
type M3 = [[C; 3]; 3];

fn vadd(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn vsub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn vscale(k: f64, a: V3) -> V3 {
    [k * a[0], k * a[1], k * a[2]]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn skew(a: V3) -> M3 {
    let z = c(0.0);
    [[z, -a[2], a[1]], [a[2], z, -a[0]], [-a[1], a[0], z]]
}
fn mv(m: &M3, a: V3) -> V3 {
    [0, 1, 2].map(|i| m[i][0] * a[0] + m[i][1] * a[1] + m[i][2] * a[2])
}
fn mm(a: &M3, b: &M3) -> M3 {
    let mut o = [[c(0.0); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}
fn tr(a: &M3) -> M3 {
    let mut o = a.to_owned();
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[j][i];
        }
    }
    o
}
fn madd(a: &M3, b: &M3) -> M3 {
    let mut o = *a;
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][j] + b[i][j];
        }
    }
    o
}
fn msub(a: &M3, b: &M3) -> M3 {
    let mut o = *a;
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][j] - b[i][j];
        }
    }
    o
}
fn creal3(a: [f64; 3]) -> V3 {
    a.map(c)
}

// ---------------------------------------------------------------------------------------------
// An independent nonlinear NED mechanization over C (WGS-84 from the published constants).

const A: f64 = 6378137.0;
const INV_F: f64 = 298.257223563;
const OMEGA_WGS84: f64 = 7.292115e-5;
const GM: f64 = 3.986004418e14;
const GAMMA_E: f64 = 9.7803253359;
const GAMMA_P: f64 = 9.8321849378;
/// TR8350.2 Table 3.4's k = bγ_p/(aγ_e) − 1 and m = ω²a²b/GM, to the table's digits (deriving
/// them from the 10-digit γ_p gives k only to ~1e-11; the test below checks that agreement).
const SOMIGLIANA_K_TABLE: f64 = 0.00193185265241;
const M_TABLE: f64 = 0.00344978650684;

/// R_N and R_E (Groves 2013 eqs. 2.105, 2.106).
fn radii_c(lat: C) -> (C, C) {
    let f = 1.0 / INV_F;
    let e2 = f * (2.0 - f);
    let s = lat.sin();
    let w = c(1.0) - e2 * s * s;
    let re = c(A) / w.sqrt();
    let rn = re * c(1.0 - e2) / w;
    (rn, re)
}

/// Normal gravity: Somigliana (TR8350.2 eq. 4-1, k and m from its Table 3.4) and the
/// second-order height expansion (TR8350.2 eq. 4-3).
fn gamma_c(lat: C, h: C) -> C {
    let f = 1.0 / INV_F;
    let e2 = f * (2.0 - f);
    let (k, m) = (SOMIGLIANA_K_TABLE, M_TABLE);
    let s2 = lat.sin() * lat.sin();
    let g0 = c(GAMMA_E) * (c(1.0) + k * s2) / (c(1.0) - e2 * s2).sqrt();
    let bracket =
        c(1.0) - (2.0 / A) * ((c(1.0 + f + m) - 2.0 * f * s2) * h) + (3.0 / (A * A)) * (h * h);
    g0 * bracket
}

#[derive(Clone, Copy)]
struct NavC {
    lat: C,
    lon: C,
    h: C,
    v: V3,
    cnb: M3,
}

/// Sensor errors and noises, body axes.
#[derive(Clone, Copy)]
struct SensorC {
    ba: V3,
    bg: V3,
    sa: V3,
    sg: V3,
    wa: V3,
    wg: V3,
}

struct RatesC {
    p: V3, // L̇, λ̇, ḣ
    v: V3,
    cnb: M3,
}

/// The mechanization: (L̇, λ̇, ḣ), v̇ⁿ = Cf̃ − (2ω_ie + ω_en)×v + g, Ċ = C[ω̃×] − [ω_in×]C, with
/// f̃ = (1 + s_a)∘f + b_a + w_a and ω̃ = (1 + s_g)∘ω + b_g + w_g.
fn mechanize(nav: &NavC, f_b: [f64; 3], w_ib: [f64; 3], e: &SensorC, omega: f64) -> RatesC {
    let (rn, re) = radii_c(nav.lat);
    let rho_n = rn + nav.h;
    let rho_e = re + nav.h;
    let (s, cl) = (nav.lat.sin(), nav.lat.cos());
    let [vn, ve, vd] = nav.v;
    let p = [vn / rho_n, ve / (rho_e * cl), -vd];
    let w_ie = [omega * cl, c(0.0), -(omega * s)];
    let w_en = [ve / rho_e, -vn / rho_n, -(ve * s / cl) / rho_e];
    let mut ft = [c(0.0); 3];
    let mut wt = [c(0.0); 3];
    for i in 0..3 {
        ft[i] = (c(1.0) + e.sa[i]) * c(f_b[i]) + e.ba[i] + e.wa[i];
        wt[i] = (c(1.0) + e.sg[i]) * c(w_ib[i]) + e.bg[i] + e.wg[i];
    }
    let g = [c(0.0), c(0.0), gamma_c(nav.lat, nav.h)];
    let cor = cross(vadd(vscale(2.0, w_ie), w_en), nav.v);
    let vdot = vadd(vsub(mv(&nav.cnb, ft), cor), g);
    let w_in = vadd(w_ie, w_en);
    let cdot = msub(&mm(&nav.cnb, &skew(wt)), &mm(&skew(w_in), &nav.cnb));
    RatesC {
        p,
        v: vdot,
        cnb: cdot,
    }
}

/// Rodrigues' rotation exp([ψ×]) by its series in θ² = ψ·ψ (enough for the tiny ψ of a complex
/// step, where θ² is O(ε²)).
fn rot_small(psi: V3) -> M3 {
    let th2 = psi[0] * psi[0] + psi[1] * psi[1] + psi[2] * psi[2];
    let a = c(1.0) - (1.0 / 6.0) * th2 + (1.0 / 120.0) * th2.powi(2);
    let b = c(0.5) - (1.0 / 24.0) * th2 + (1.0 / 720.0) * th2.powi(2);
    let k = skew(psi);
    let k2 = mm(&k, &k);
    let mut r = [[c(0.0); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a * k[i][j] + b * k2[i][j] + c(if i == j { 1.0 } else { 0.0 });
        }
    }
    r
}

fn dcm_c(roll: C, pitch: C, yaw: C) -> M3 {
    let (sr, cr) = (roll.sin(), roll.cos());
    let (sp, cp) = (pitch.sin(), pitch.cos());
    let (sy, cy) = (yaw.sin(), yaw.cos());
    let z = c(0.0);
    let one = c(1.0);
    let rz = [[cy, -sy, z], [sy, cy, z], [z, z, one]];
    let ry = [[cp, z, sp], [z, one, z], [-sp, z, cp]];
    let rx = [[one, z, z], [z, cr, -sr], [z, sr, cr]];
    mm(&rz, &mm(&ry, &rx))
}

/// The truth at a point: nav state, body specific force and body rate, from a sample and its
/// Euler rates (the body rate from Ċ by a complex step in time, Ċ = C[ω×] − [ω_in×]C).
struct Truth {
    nav: NavC,
    f_b: [f64; 3],
    w_ib: [f64; 3],
    omega: f64,
}

const EPS: f64 = 1e-30;

fn truth_of(s: &Sample, rates: [f64; 3], omega: f64) -> Truth {
    let cnb = dcm_c(c(s.roll_rad), c(s.pitch_rad), c(s.yaw_rad));
    let nav = NavC {
        lat: c(s.lat_rad),
        lon: c(s.lon_rad),
        h: c(s.h_m),
        v: creal3(s.v_ned),
        cnb,
    };
    let f_b = mv(&tr(&cnb), creal3(s.f_ned)).map(|x| x.re);
    let ct = |x: f64, r: f64| C { re: x, im: EPS * r };
    let cd = dcm_c(
        ct(s.roll_rad, rates[0]),
        ct(s.pitch_rad, rates[1]),
        ct(s.yaw_rad, rates[2]),
    );
    let cdot: M3 = cd.map(|row| row.map(|x| c(x.im / EPS)));
    let (rn, re) = radii_c(nav.lat);
    let lat = nav.lat;
    let w_ie = [omega * lat.cos(), c(0.0), -(omega * lat.sin())];
    let [vn, ve, _] = nav.v;
    let w_en = [
        ve / (re + nav.h),
        -vn / (rn + nav.h),
        -(ve * lat.sin() / lat.cos()) / (re + nav.h),
    ];
    let w_in = vadd(w_ie, w_en);
    // [ω_ib×] = Cᵀ(Ċ + [ω_in×]C)
    let wx = mm(&tr(&cnb), &madd(&cdot, &mm(&skew(w_in), &cnb)));
    let w_ib = [wx[2][1].re, wx[0][2].re, wx[1][0].re];
    Truth {
        nav,
        f_b,
        w_ib,
        omega,
    }
}

/// T(L, h) = diag(R_N + h, (R_E + h) cos L, −1): δr = T (δL, δλ, δh).
fn t_diag(lat: C, h: C) -> V3 {
    let (rn, re) = radii_c(lat);
    [rn + h, (re + h) * lat.cos(), c(-1.0)]
}

/// ẋ(x, w) of the 21 error states, with τ per bias axis (β = 1/τ).
fn error_rate(tru: &Truth, x: &[C; 21], w_b: &[C; 6], w: &[C; 6], beta: &[f64; 6]) -> [C; 21] {
    let nav = &tru.nav;
    let zero = SensorC {
        ba: [c(0.0); 3],
        bg: [c(0.0); 3],
        sa: [c(0.0); 3],
        sg: [c(0.0); 3],
        wa: [c(0.0); 3],
        wg: [c(0.0); 3],
    };
    let rt = mechanize(nav, tru.f_b, tru.w_ib, &zero, tru.omega);
    let t = t_diag(nav.lat, nav.h);
    // Ṫ along the truth, by a complex step in time.
    let tt = t_diag(
        C {
            re: nav.lat.re,
            im: EPS * rt.p[0].re,
        },
        C {
            re: nav.h.re,
            im: EPS * rt.p[2].re,
        },
    );
    let tdot = tt.map(|v| v.im / EPS);
    let dp = [x[0] / t[0], x[1] / t[1], x[2] / t[2]];
    let est = NavC {
        lat: nav.lat + dp[0],
        lon: nav.lon + dp[1],
        h: nav.h + dp[2],
        v: vadd(nav.v, [x[3], x[4], x[5]]),
        cnb: mm(&rot_small([x[6], x[7], x[8]]), &nav.cnb),
    };
    let sens = SensorC {
        ba: [x[9], x[10], x[11]],
        bg: [x[12], x[13], x[14]],
        sa: [x[15], x[16], x[17]],
        sg: [x[18], x[19], x[20]],
        wa: [w[0], w[1], w[2]],
        wg: [w[3], w[4], w[5]],
    };
    let re = mechanize(&est, tru.f_b, tru.w_ib, &sens, tru.omega);
    let mut out = [c(0.0); 21];
    for i in 0..3 {
        out[i] = tdot[i] * dp[i] + t[i] * (re.p[i] - rt.p[i]);
        out[3 + i] = re.v[i] - rt.v[i];
    }
    // ψ̇ = vee of the antisymmetric part of d/dt(Ĉ Cᵀ).
    let ed = madd(&mm(&re.cnb, &tr(&nav.cnb)), &mm(&est.cnb, &tr(&rt.cnb)));
    out[6] = c(0.5) * (ed[2][1] - ed[1][2]);
    out[7] = c(0.5) * (ed[0][2] - ed[2][0]);
    out[8] = c(0.5) * (ed[1][0] - ed[0][1]);
    for i in 0..6 {
        out[9 + i] = -(beta[i] * x[9 + i]) + w_b[i];
    }
    out
}

/// Complex-step F (21 × 21) and G (21 × 12).
fn complex_step(tru: &Truth, beta: &[f64; 6]) -> (Mat<f64>, Mat<f64>) {
    let h = 1e-20;
    let zero21 = [c(0.0); 21];
    let zero6 = [c(0.0); 6];
    let mut f = Mat::zeros(21, 21);
    for j in 0..21 {
        let mut x = zero21;
        x[j] = C { re: 0.0, im: h };
        let r = error_rate(tru, &x, &zero6, &zero6, beta);
        for i in 0..21 {
            f[(i, j)] = r[i].im / h;
        }
    }
    let mut g = Mat::zeros(21, 12);
    for j in 0..12 {
        let (mut wb, mut w) = (zero6, zero6);
        if j < 6 {
            w[j] = C { re: 0.0, im: h };
        } else {
            wb[j - 6] = C { re: 0.0, im: h };
        }
        let r = error_rate(tru, &zero21, &wb, &w, beta);
        for i in 0..21 {
            g[(i, j)] = r[i].im / h;
        }
    }
    (f, g)
}

// ---------------------------------------------------------------------------------------------
// Test fixtures.

fn q(v: f64, u: &str) -> Option<Quantity> {
    Some(Quantity::new(v, u))
}

/// An IMU whose axes all differ (so G·Q·Gᵀ turns with the attitude), with Gauss–Markov biases.
fn uneven_imu() -> ImuSpec {
    let mut sheet = ImuDatasheet::default();
    sheet.accel.all = SensorDatasheet {
        noise_density: q(0.05, "m/s/sqrt(hr)"),
        bias_sigma: q(0.5, "mg"),
        bias_tau: q(300.0, "s"),
        turn_on_sigma: q(2.0, "mg"),
        scale_factor_sigma: q(300.0, "ppm"),
        ..Default::default()
    };
    sheet.accel.axes[1].noise_density = q(150.0, "ug/sqrt(Hz)");
    sheet.accel.axes[2].bias_tau = q(20.0, "min");
    sheet.gyro.all = SensorDatasheet {
        noise_density: q(0.3, "deg/sqrt(hr)"),
        bias_sigma: q(10.0, "deg/hr"),
        bias_tau: q(1.0, "hr"),
        scale_factor_sigma: q(100.0, "ppm"),
        ..Default::default()
    };
    sheet.gyro.axes[0].noise_density = q(0.004, "deg/s/sqrt(Hz)");
    sheet.gyro.axes[2].noise_density = q(0.1, "deg/sqrt(hr)");
    sheet.gyro.axes[2].bias_tau = q(500.0, "s");
    ImuSpec::from_datasheet(&sheet, "imu").expect("valid datasheet")
}

/// An IMU with random-constant biases (τ = ∞, no random walk) and equal axes.
fn constant_bias_imu(accel_bias: &str, gyro_bias: &str) -> ImuSpec {
    let parse = |s: &str| Some(Quantity::parse(s).unwrap());
    let mut sheet = ImuDatasheet::default();
    sheet.accel.all = SensorDatasheet {
        noise_density: q(0.05, "m/s/sqrt(hr)"),
        turn_on_sigma: parse(accel_bias),
        ..Default::default()
    };
    sheet.gyro.all = SensorDatasheet {
        noise_density: q(0.3, "deg/sqrt(hr)"),
        turn_on_sigma: parse(gyro_bias),
        ..Default::default()
    };
    ImuSpec::from_datasheet(&sheet, "imu").unwrap()
}

fn model(states: InsStates, earth_rate: f64, imu: ImuSpec) -> InsModel {
    InsModel::new(
        "ins",
        InsOptions {
            states,
            earth_rate_rps: earth_rate,
        },
        imu,
    )
    .unwrap()
}

fn deg(x: f64) -> f64 {
    x.to_radians()
}

fn stationary(lat_deg: f64, h: f64, rpy_deg: [f64; 3], duration: f64) -> Trajectory {
    Builtin::Stationary(Stationary {
        lat_rad: deg(lat_deg),
        lon_rad: deg(10.0),
        h_m: h,
        roll_rad: deg(rpy_deg[0]),
        pitch_rad: deg(rpy_deg[1]),
        yaw_rad: deg(rpy_deg[2]),
        duration_s: duration,
        dt_s: 1.0,
    })
    .generate()
    .unwrap()
}

fn straight() -> Trajectory {
    Builtin::Straight(Straight {
        lat_rad: deg(45.0),
        lon_rad: deg(-120.0),
        h_m: 10_000.0,
        speed_mps: 250.0,
        heading_rad: deg(40.0),
        duration_s: 1200.0,
        dt_s: 1.0,
    })
    .generate()
    .unwrap()
}

fn turn() -> Trajectory {
    Builtin::Turn(Turn {
        lat_rad: deg(52.0),
        lon_rad: deg(179.99),
        h_m: 300.0,
        speed_mps: 80.0,
        heading_rad: deg(10.0),
        size: TurnSize::RadiusM(1500.0),
        duration_s: 120.0,
        dt_s: 0.5,
    })
    .generate()
    .unwrap()
}

/// A point not on any generated trajectory: every velocity component, attitude angle, Euler
/// rate and specific-force component nonzero (the Jacobian holds at any point).
fn generic_sample() -> (Sample, [f64; 3]) {
    (
        Sample {
            t_s: 0.0,
            lat_rad: deg(-33.0),
            lon_rad: deg(151.0),
            h_m: 3000.0,
            v_ned: [120.0, -75.0, -6.0],
            roll_rad: deg(12.0),
            pitch_rad: deg(-7.0),
            yaw_rad: deg(200.0 - 360.0),
            f_ned: [0.8, -1.3, -9.6],
        },
        [0.02, -0.01, 0.05],
    )
}

/// The linearization points of the Jacobian tests: (label, sample, Euler rates).
fn jacobian_points() -> Vec<(String, Sample, [f64; 3])> {
    let mut pts = Vec::new();
    for (lat, h, rpy) in [
        (0.0, 0.0, [2.0, -3.0, 30.0]),
        (45.0, 100.0, [0.0, 0.0, 120.0]),
        (70.0, 2000.0, [-1.0, 4.0, -60.0]),
    ] {
        let tr = stationary(lat, h, rpy, 60.0);
        pts.push((
            format!("stationary {lat}°"),
            tr.at(30.0).unwrap(),
            tr.euler_rates_at(30.0).unwrap(),
        ));
    }
    let s = straight();
    pts.push((
        "straight".into(),
        s.at(600.0).unwrap(),
        s.euler_rates_at(600.0).unwrap(),
    ));
    let t = turn();
    pts.push((
        "mid-turn".into(),
        t.at(60.0).unwrap(),
        t.euler_rates_at(60.0).unwrap(),
    ));
    let (g, r) = generic_sample();
    pts.push(("generic (climbing, tilted)".into(), g, r));
    pts
}

/// Characteristic scales of the states (Schuler-balanced): position R, velocity Rω_s, attitude
/// 1, accelerometer bias g, gyro bias ω_s, scale factors 1. F_ij s_j/s_i is then in 1/s for
/// every entry and comparable across blocks.
fn scales() -> [f64; 21] {
    let r = 6.4e6;
    let w = (9.8f64 / r).sqrt();
    let mut s = [1.0; 21];
    for i in 0..3 {
        s[i] = r;
        s[3 + i] = r * w;
        s[9 + i] = 9.8;
        s[12 + i] = w;
    }
    s
}

/// Compares `lib` with the reference `cs`: every entry where `lib` is nonzero within `rel`
/// relative of `cs`; where `lib` is exactly zero, |cs| scaled by the state scales is below
/// `zero_floor` (1/s). Returns (worst relative error, worst scaled |cs| at lib's zeros, nonzeros).
fn compare(
    lib: &Mat<f64>,
    cs: &Mat<f64>,
    row_scale: &[f64],
    col_scale: &[f64],
    what: &str,
) -> (f64, f64, usize) {
    let (mut worst, mut worst_zero, mut nz) = (0.0f64, 0.0f64, 0);
    for i in 0..lib.nrows() {
        for j in 0..lib.ncols() {
            let (a, b) = (lib[(i, j)], cs[(i, j)]);
            if a == 0.0 {
                let scaled = b.abs() * col_scale[j] / row_scale[i];
                worst_zero = worst_zero.max(scaled);
                assert!(
                    scaled <= 1e-15,
                    "{what}: F[{i}][{j}] is 0 but the complex step gives {b:e} (scaled {scaled:e})"
                );
            } else {
                nz += 1;
                let rel = (a - b).abs() / b.abs();
                worst = worst.max(rel);
                assert!(
                    rel <= 1e-7,
                    "{what}: [{i}][{j}] = {a:e}, complex step {b:e}, relative {rel:e}"
                );
            }
        }
    }
    (worst, worst_zero, nz)
}

#[test]
fn f_and_gqgt_equal_the_complex_step_jacobian_of_the_nonlinear_mechanization() {
    let imu = uneven_imu();
    let beta: [f64; 6] = [0, 1, 2]
        .map(|i| imu.accel[i].bias.beta())
        .into_iter()
        .chain([0, 1, 2].map(|i| imu.gyro[i].bias.beta()))
        .collect::<Vec<_>>()
        .try_into()
        .unwrap();
    let s = scales();
    // Noise-channel scales: a white acceleration density drives velocity, etc.
    for (label, sample, rates) in jacobian_points() {
        let full = model(
            InsStates::ScaleFactors21,
            geodesy::EARTH_RATE_RPS,
            imu.clone(),
        );
        let pt = NavPoint::from_sample(&sample, rates, geodesy::EARTH_RATE_RPS);
        let tru = truth_of(&sample, rates, OMEGA_WGS84);
        let (f_cs, g_cs) = complex_step(&tru, &beta);
        let f = full.f(&pt);
        let (wf, zf, nzf) = compare(&f, &f_cs, &s, &s, &format!("{label}: F"));
        // G·Q·Gᵀ from the complex-step G and the library's Q.
        let qm = full.q();
        let w_cs = &g_cs * &qm * g_cs.transpose();
        let w = full.gqgt(&pt);
        let (wg, zg, nzg) = compare(
            &w,
            &w_cs,
            &s.map(|x| x),
            &s.map(|x| 1.0 / x),
            &format!("{label}: GQGᵀ"),
        );
        // G itself too.
        let g = full.g(&pt);
        let gs: Vec<f64> = (0..12).map(|j| [s[3], s[6], s[9], s[12]][j / 3]).collect();
        compare(&g, &g_cs, &s, &gs, &format!("{label}: G"));
        println!(
            "{label}: F {nzf} nonzeros, worst relative {wf:.1e}, worst scaled residue at zeros {zf:.1e}; GQGᵀ {nzg} nonzeros, worst relative {wg:.1e} ({zg:.1e})"
        );
        // The 9- and 15-state options are the leading blocks of the 21-state model.
        for states in [InsStates::Nav9, InsStates::Biases15] {
            let m = model(states, geodesy::EARTH_RATE_RPS, imu.clone());
            let n = m.n();
            let (fs, ws, gsm) = (m.f(&pt), m.gqgt(&pt), m.g(&pt));
            for i in 0..n {
                for j in 0..n {
                    assert_eq!(fs[(i, j)], f[(i, j)]);
                    assert_eq!(ws[(i, j)], w[(i, j)]);
                }
                for j in 0..m.p() {
                    assert_eq!(gsm[(i, j)], g[(i, j)]);
                }
            }
        }
    }
}

#[test]
fn gravity_and_radii_derivatives_equal_complex_steps() {
    for lat_d in [0.0, 10.0, 45.0, 70.0, -60.0] {
        for h in [0.0, 500.0, 12_000.0] {
            let lat = deg(lat_d);
            let gl = gamma_c(C { re: lat, im: 1e-30 }, c(h));
            let gh = gamma_c(c(lat), C { re: h, im: 1e-30 });
            let lib = geodesy::gravity(lat, h);
            assert!(
                (lib.gamma_mps2 - gl.re).abs() <= 1e-14 * gl.re,
                "γ({lat_d}, {h}) = {} vs {}",
                lib.gamma_mps2,
                gl.re
            );
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-300);
            if lat_d != 0.0 {
                assert!(
                    rel(lib.d_gamma_dlat, gl.im / 1e-30) < 1e-12,
                    "{lat_d} {h}: {} {}",
                    lib.d_gamma_dlat,
                    gl.im / 1e-30
                );
            } else {
                assert!(lib.d_gamma_dlat.abs() < 1e-18);
            }
            assert!(rel(lib.d_gamma_dh, gh.im / 1e-30) < 1e-12);
            let (rn, re) = radii_c(C { re: lat, im: 1e-30 });
            let r = geodesy::radii(lat);
            assert!(rel(r.meridian_m, rn.re) < 1e-15 && rel(r.transverse_m, re.re) < 1e-15);
            if lat_d != 0.0 {
                assert!(rel(r.d_meridian_dlat, rn.im / 1e-30) < 1e-12);
                assert!(rel(r.d_transverse_dlat, re.im / 1e-30) < 1e-12);
            }
        }
    }
    // The table's k and m agree with their definitions from γ_e, γ_p, b, ω and GM to the
    // precision of the published 10-digit γ_p.
    let b = A * (1.0 - 1.0 / INV_F);
    assert!((b * GAMMA_P / (A * GAMMA_E) - 1.0 - SOMIGLIANA_K_TABLE).abs() < 2e-11);
    assert!((OMEGA_WGS84 * OMEGA_WGS84 * A * A * b / GM - M_TABLE).abs() < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// Closed forms.

/// The 9-state F at a stationary, level, north-facing point.
fn stationary_point(lat_deg: f64, h: f64, omega: f64) -> (NavPoint, Trajectory) {
    let tr = stationary(lat_deg, h, [0.0, 0.0, 0.0], 7200.0);
    let s = tr.at(0.0).unwrap();
    (NavPoint::from_sample(&s, [0.0; 3], omega), tr)
}

/// Eigenvalues of D⁻¹ F D (the same eigenvalues, better scaled for the solver).
fn eigenvalues(f: &Mat<f64>) -> Vec<(f64, f64)> {
    let s = scales();
    let n = f.nrows();
    let b = Mat::from_fn(n, n, |i, j| f[(i, j)] * s[j] / s[i]);
    let mut ev: Vec<(f64, f64)> = b
        .eigenvalues()
        .unwrap()
        .iter()
        .map(|z| (z.re, z.im))
        .collect();
    ev.sort_by(|a, b| (a.1, a.0).partial_cmp(&(b.1, b.0)).unwrap());
    ev
}

/// Matches every expected eigenvalue with a distinct computed one; returns the worst
/// |λ − expected| / scale.
fn match_eigen(got: &[(f64, f64)], want: &[(f64, f64)], scale: f64) -> f64 {
    assert_eq!(got.len(), want.len());
    let mut used = vec![false; got.len()];
    let mut worst = 0.0f64;
    for w in want {
        let (k, d) = got
            .iter()
            .enumerate()
            .filter(|(k, _)| !used[*k])
            .map(|(k, g)| (k, ((g.0 - w.0).powi(2) + (g.1 - w.1).powi(2)).sqrt()))
            .min_by(|a, b| a.1.partial_cmp(&b.1).unwrap())
            .unwrap();
        used[k] = true;
        worst = worst.max(d / scale);
    }
    worst
}

#[test]
fn stationary_eigenvalues_without_earth_rate_are_exact() {
    for lat_d in [0.0, 45.0, 70.0] {
        let (pt, _) = stationary_point(lat_d, 0.0, 0.0);
        let m = model(InsStates::Nav9, 0.0, uneven_imu());
        let f = m.f(&pt);
        let r = geodesy::radii(pt.lat_rad);
        let g = geodesy::gravity(pt.lat_rad, 0.0);
        let wn = (g.gamma_mps2 / r.meridian_m).sqrt();
        let we = (g.gamma_mps2 / r.transverse_m).sqrt();
        let kv = (-g.d_gamma_dh).sqrt();
        let want = [
            (0.0, 0.0),
            (0.0, 0.0),
            (0.0, 0.0),
            (0.0, wn),
            (0.0, -wn),
            (0.0, we),
            (0.0, -we),
            (kv, 0.0),
            (-kv, 0.0),
        ];
        let worst = match_eigen(&eigenvalues(&f), &want, wn);
        println!(
            "stationary {lat_d}°, Ω = 0: eigenvalues within {worst:.1e}·ω_s; Schuler N/E {:.4}/{:.4} min, vertical time constant {:.1} s",
            2.0 * PI / wn / 60.0,
            2.0 * PI / we / 60.0,
            1.0 / kv
        );
        assert!(worst <= 1e-9, "{lat_d}°: {worst:e}");
        // The vertical rate is √(2g/R) up to the O(f, m) terms of the TR8350.2 gradient.
        let r_mean = (r.meridian_m * r.transverse_m).sqrt();
        assert!((kv / (2.0 * g.gamma_mps2 / r_mean).sqrt() - 1.0).abs() < 4e-3);
    }
}

#[test]
fn stationary_eigenvalues_with_earth_rate_follow_the_textbook_split() {
    // Textbook (Titterton & Weston 2004 ch. 12): spherical Earth, vertical channel cut,
    // (s² + Ω²)[(s² + ω_s²)² + 4s²Ω² sin²L] = 0, so s = ±iΩ (the 24-h modes) and
    // s = ±i(√(ω_s² + Ω² sin²L) ± Ω sin L) (Schuler split by Foucault); the vertical ±√(2g/R)
    // (here √(−∂γ/∂h)) on its own. Neglected by the textbook: the ellipsoid's ω_N ≠ ω_E
    // (|ω_N − ω_E| ≈ ω_s e² cos²L/2, 4.2e-6 rad/s at the equator; ω_s is taken as √(ω_N ω_E)),
    // and the Coriolis coupling 2Ω cos L of the vertical channel with the east one, which moves
    // eigenvalues by O((2Ω cos L)²/k). The tolerance is twice their sum.
    let om = geodesy::EARTH_RATE_RPS;
    for lat_d in [0.0, 45.0, 70.0] {
        let (pt, _) = stationary_point(lat_d, 0.0, om);
        let m = model(InsStates::Nav9, om, uneven_imu());
        let f = m.f(&pt);
        let lat = pt.lat_rad;
        let r = geodesy::radii(lat);
        let g = geodesy::gravity(lat, 0.0);
        let wn = (g.gamma_mps2 / r.meridian_m).sqrt();
        let we = (g.gamma_mps2 / r.transverse_m).sqrt();
        let ws = (wn * we).sqrt();
        let kv = (-g.d_gamma_dh).sqrt();
        let os = om * lat.sin();
        let a = (ws * ws + os * os).sqrt();
        let want = [
            (0.0, om),
            (0.0, -om),
            (0.0, a + os),
            (0.0, -(a + os)),
            (0.0, a - os),
            (0.0, -(a - os)),
            (kv, 0.0),
            (-kv, 0.0),
            (0.0, 0.0),
        ];
        let got = eigenvalues(&f);
        let worst = match_eigen(&got, &want, 1.0);
        // Size of the neglected terms (absolute, rad/s).
        let ellipsoid = (wn - we).abs();
        let vertical = (2.0 * om * lat.cos()).powi(2) / kv;
        let bound = 2.0 * (ellipsoid + vertical) + 1e-12;
        println!(
            "stationary {lat_d}°, Earth rate: eigenvalues within {worst:.2e} rad/s of the textbook (neglected terms {ellipsoid:.1e} + {vertical:.1e}); Foucault split {:.3e}, {got:?}",
            2.0 * os
        );
        assert!(worst <= bound, "{lat_d}°: {worst:e} > {bound:e}");
    }
}

/// x(t) = e^{Ft} x0.
fn respond(f: &Mat<f64>, x0: &[f64], t: f64) -> Vec<f64> {
    let n = f.nrows();
    let ft = Mat::from_fn(n, n, |i, j| f[(i, j)] * t);
    let phi = expm(ft.as_ref());
    (0..n)
        .map(|i| (0..n).map(|j| phi[(i, j)] * x0[j]).sum())
        .collect()
}

/// The north channel of a stationary, level, north-facing point at 45° without Earth rate:
/// the 15-state F, ω_s² = γ/ρ_N, ρ_N and γ.
fn north_channel() -> (Mat<f64>, f64, f64, f64) {
    let (pt, _) = stationary_point(45.0, 0.0, 0.0);
    let m = model(
        InsStates::Biases15,
        0.0,
        constant_bias_imu("1 mg", "1 deg/hr"),
    );
    let rho = geodesy::radii(pt.lat_rad).meridian_m;
    let g = geodesy::gravity(pt.lat_rad, 0.0).gamma_mps2;
    (m.f(&pt), (g / rho).sqrt(), rho, g)
}

/// Checks the states `idx` of x(t) against `want(t)` to 1e-9 of `amp` (the closed form's
/// amplitude per state) over an hour, and that the states `quiet` stay exactly zero.
fn check_response(
    f: &Mat<f64>,
    x0: &[f64],
    idx: &[usize],
    amp: &[f64],
    want: &dyn Fn(f64) -> Vec<f64>,
    quiet: &[usize],
    what: &str,
) {
    let mut worst = 0.0f64;
    for t in [60.0, 600.0, 1234.5, 2530.0, 3600.0] {
        let x = respond(f, x0, t);
        let w = want(t);
        for (k, &i) in idx.iter().enumerate() {
            let e = (x[i] - w[k]).abs() / amp[k];
            worst = worst.max(e);
            assert!(
                e <= 1e-9,
                "{what}: state {i} at t = {t}: {} vs closed form {} (error {e:e} of the amplitude)",
                x[i],
                w[k]
            );
        }
        for &i in quiet {
            assert_eq!(x[i], 0.0, "{what}: state {i} should not be excited");
        }
    }
    println!("{what}: worst error {worst:.1e} of the amplitude");
}

#[test]
fn single_channel_responses_match_the_textbook_forms_without_earth_rate() {
    let (f, w, rho, g) = north_channel();
    let quiet = [1, 4, 6]; // the east channel: dr_e, dv_e, psi_n
    // Accelerometer bias b along body x = north: δr_N = b(1 − cos ωt)/ω², δv_N = b sin ωt/ω,
    // ψ_E = b(1 − cos ωt)/g.
    let b = 1e-3;
    let mut x0 = vec![0.0; 15];
    x0[9] = b;
    check_response(
        &f,
        &x0,
        &[0, 3, 7],
        &[2.0 * b / (w * w), b / w, 2.0 * b / g],
        &|t| {
            let (s, c) = (w * t).sin_cos();
            vec![b * (1.0 - c) / (w * w), b * s / w, b * (1.0 - c) / g]
        },
        &quiet,
        "accelerometer bias (north)",
    );
    // Initial tilt ψ_E(0) = ψ0: δr_N = −ρψ0(1 − cos ωt), δv_N = −gψ0 sin ωt/ω, ψ_E = ψ0 cos ωt.
    let p0 = 1e-3;
    let mut x0 = vec![0.0; 15];
    x0[7] = p0;
    check_response(
        &f,
        &x0,
        &[0, 3, 7],
        &[2.0 * rho * p0, g * p0 / w, p0],
        &|t| {
            let (s, c) = (w * t).sin_cos();
            vec![-rho * p0 * (1.0 - c), -g * p0 * s / w, p0 * c]
        },
        &quiet,
        "initial tilt (east axis)",
    );
    // Gyro bias b_g along body y = east: ψ_E = b_g sin ωt/ω, δv_N = −ρ b_g(1 − cos ωt),
    // δr_N = −ρ b_g(t − sin ωt/ω).
    let bg = 1e-6;
    let mut x0 = vec![0.0; 15];
    x0[13] = bg;
    check_response(
        &f,
        &x0,
        &[0, 3, 7],
        &[rho * bg * 3600.0, 2.0 * rho * bg, bg / w],
        &|t| {
            let (s, c) = (w * t).sin_cos();
            vec![-rho * bg * (t - s / w), -rho * bg * (1.0 - c), bg * s / w]
        },
        &quiet,
        "gyro bias (east axis)",
    );
    // The vertical channel: an accelerometer bias b along body z = down diverges as
    // δr_D = b(cosh kt − 1)/k², δv_D = b sinh kt/k, k² = −∂γ/∂h ≈ 2g/R.
    let k = (-geodesy::gravity(deg(45.0), 0.0).d_gamma_dh).sqrt();
    let bz = 1e-4;
    let mut x0 = vec![0.0; 15];
    x0[11] = bz;
    let big = (k * 3600.0).cosh();
    check_response(
        &f,
        &x0,
        &[2, 5],
        &[bz * big / (k * k), bz * big / k],
        &|t| {
            vec![
                bz * ((k * t).cosh() - 1.0) / (k * k),
                bz * (k * t).sinh() / k,
            ]
        },
        &[0, 1, 3, 4, 6, 7, 8],
        "accelerometer bias (vertical)",
    );
}

#[test]
fn the_north_channel_is_the_schuler_scenario() {
    let sc =
        truthsim::scenario::Scenario::load("scenarios/schuler.toml").expect("schuler.toml loads");
    let fs = sc.model.f0();
    assert_eq!((fs.nrows(), fs.ncols()), (3, 3));
    let (pt, _) = stationary_point(45.0, 0.0, 0.0);
    let m = model(InsStates::Nav9, 0.0, uneven_imu());
    let f = m.f(&pt);
    let g = m.g(&pt);
    let idx = [0usize, 3, 7]; // dr_n, dv_n, psi_e
    let rho = geodesy::radii(pt.lat_rad).meridian_m;
    let gamma = geodesy::gravity(pt.lat_rad, 0.0).gamma_mps2;
    // The scenario's F with its constants (g = 9.81, 1/R = 1/6.378e6) replaced by the block's
    // (γ(45°), 1/(R_N + h)): equal entry for entry, the same zero pattern.
    assert_eq!(fs[(1, 2)], -9.81);
    assert!((fs[(2, 1)] - 1.0 / 6.378e6).abs() < 1e-22);
    let mut want = fs.to_owned();
    want[(1, 2)] = -gamma;
    want[(2, 1)] = 1.0 / rho;
    for i in 0..3 {
        for j in 0..3 {
            assert_eq!(
                f[(idx[i], idx[j])],
                want[(i, j)],
                "F[{}][{}]",
                idx[i],
                idx[j]
            );
        }
        // Decoupled from the other navigation states.
        for j in 0..9 {
            if !idx.contains(&j) {
                assert_eq!(f[(idx[i], j)], 0.0, "row {} col {j}", idx[i]);
            }
        }
    }
    // The scenario's noise enters v and φ with unit gains; the block's w_a,x and w_g,y do the
    // same at this attitude (Cⁿ_b = I).
    for (i, row) in idx.iter().enumerate() {
        for j in 0..6 {
            let expect = match (i, j) {
                (1, 0) | (2, 4) => 1.0,
                _ => 0.0,
            };
            assert_eq!(g[(*row, j)], expect);
        }
    }
    // The Schuler periods agree to the difference of the constants (0.2 %).
    let p_block = 2.0 * PI * (rho / gamma).sqrt();
    let p_scen = 2.0 * PI * (6.378e6f64 / 9.81).sqrt();
    assert!(
        (p_block / p_scen - 1.0).abs() < 2e-3,
        "{p_block} vs {p_scen}"
    );
}

/// A 15-state LinearModel of the stationary point, only one bias uncertain, no noise.
fn one_bias_model(state: usize, sigma: f64) -> (truthsim::model::LinearModel, f64, f64) {
    use truthsim::model::{LinearModel, ModelParts, StateInfo};
    let (pt, _) = stationary_point(45.0, 0.0, 0.0);
    let mut imu = constant_bias_imu("0 mg", "0 deg/hr");
    for a in imu.accel.iter_mut().chain(imu.gyro.iter_mut()) {
        a.noise_density = 0.0;
    }
    let m = model(InsStates::Biases15, 0.0, imu);
    let mut p0 = m.p0(&[0.0; 9]);
    p0[(state, state)] = sigma * sigma;
    let states = m
        .state_names()
        .into_iter()
        .zip(m.state_units())
        .map(|(name, unit)| StateInfo {
            name,
            unit: unit.to_string(),
        })
        .collect();
    let lm = LinearModel::new(ModelParts {
        states,
        noise_names: m.noise_names(),
        measurement_names: vec![],
        f: m.f(&pt),
        f_varying: vec![],
        w_varying: Vec::new(),
        g: m.g(&pt),
        q: m.q(),
        h: None,
        r: None,
        p0,
        x0_mean: vec![0.0; 15],
        input: None,
    })
    .expect("the block's matrices make a valid LinearModel");
    let rho = geodesy::radii(pt.lat_rad).meridian_m;
    let g = geodesy::gravity(pt.lat_rad, 0.0).gamma_mps2;
    (lm, (g / rho).sqrt(), rho)
}

#[test]
fn one_hour_sigma_of_a_single_bias_follows_the_closed_form() {
    use truthsim::discrete::{DiscreteModel, QdMethod};
    use truthsim::model::{Evaluate, TimeGrid};
    use truthsim::propagate::propagate;
    let grid = TimeGrid::new(60.0, 3600.0, Evaluate::Left, 1).unwrap();
    // Accelerometer bias (random constant, σ = 1 mg): σ_rN(t) = σ(1 − cos ωt)/ω².
    let sa = 1e-3 * 9.80665;
    let (lm, w, rho) = one_bias_model(9, sa);
    let dm = DiscreteModel::new(&lm, &grid, QdMethod::Exact).unwrap();
    let an = propagate(&lm, &grid, &dm);
    let mut worst = 0.0f64;
    for (k, t) in an.times.iter().enumerate() {
        let want = sa * (1.0 - (w * t).cos()) / (w * w);
        let got = an.cov[k][(0, 0)].sqrt();
        worst = worst.max((got - want).abs() / (2.0 * sa / (w * w)));
    }
    println!("σ_rN(t) of a 1 mg accelerometer bias over 1 h: worst error {worst:.1e} of 2σ/ω²");
    assert!(worst <= 1e-9);
    // Gyro bias (σ = 1 deg/hr): σ_rN(t) = ρσ(t − sin ωt/ω).
    let sg = (1.0f64).to_radians() / 3600.0;
    let (lm, w, rho2) = one_bias_model(13, sg);
    assert_eq!(rho, rho2);
    let dm = DiscreteModel::new(&lm, &grid, QdMethod::Exact).unwrap();
    let an = propagate(&lm, &grid, &dm);
    let mut worst = 0.0f64;
    for (k, t) in an.times.iter().enumerate() {
        let want = rho * sg * (t - (w * t).sin() / w);
        let got = an.cov[k][(0, 0)].sqrt();
        worst = worst.max((got - want).abs() / (rho * sg * 3600.0));
    }
    println!("σ_rN(t) of a 1 deg/hr gyro bias over 1 h: worst error {worst:.1e} of ρσT");
    assert!(worst <= 1e-9);
}

#[test]
fn gqgt_turns_with_the_attitude_only_when_the_axes_differ() {
    let pt_at = |yaw: f64, roll: f64| {
        let tr = stationary(45.0, 0.0, [roll, 0.0, yaw], 10.0);
        NavPoint::from_sample(&tr.at(0.0).unwrap(), [0.0; 3], geodesy::EARTH_RATE_RPS)
    };
    let (a, b) = (pt_at(0.0, 0.0), pt_at(90.0, 30.0));
    let uneven = model(InsStates::Biases15, geodesy::EARTH_RATE_RPS, uneven_imu());
    let (wa, wb) = (uneven.gqgt(&a), uneven.gqgt(&b));
    assert!(
        (wa[(3, 3)] - wb[(3, 3)]).abs() > 0.1 * wa[(3, 3)],
        "the velocity block must turn with yaw"
    );
    assert!(wb[(4, 5)] != 0.0, "roll couples east and down noise");
    let even = model(
        InsStates::Biases15,
        geodesy::EARTH_RATE_RPS,
        constant_bias_imu("1 mg", "1 deg/hr"),
    );
    let (ea, eb) = (even.gqgt(&a), even.gqgt(&b));
    let qv = even.q()[(0, 0)];
    for i in 0..15 {
        for j in 0..15 {
            assert!(
                (ea[(i, j)] - eb[(i, j)]).abs() <= 1e-15 * qv.max(ea[(i, i)]),
                "[{i}][{j}]"
            );
        }
        assert_eq!(ea[(i, i)] == 0.0, eb[(i, i)] == 0.0);
    }
    // Exactly symmetric.
    for i in 0..15 {
        for j in 0..15 {
            assert_eq!(wb[(i, j)], wb[(j, i)]);
        }
    }
}

#[test]
fn names_units_and_p0() {
    let m = model(
        InsStates::ScaleFactors21,
        geodesy::EARTH_RATE_RPS,
        uneven_imu(),
    );
    let names = m.state_names();
    assert_eq!(&names[..3], &["ins_dr_n", "ins_dr_e", "ins_dr_d"]);
    assert_eq!(names[6], "ins_psi_n");
    assert_eq!(names[14], "ins_bg_z");
    assert_eq!(names[20], "ins_sg_z");
    assert_eq!(m.state_units()[3], "m/s");
    assert_eq!(m.state_units()[12], "rad/s");
    assert_eq!(m.noise_names()[11], "ins_wbg_z");
    let nine = model(InsStates::Nav9, 0.0, uneven_imu());
    assert_eq!(
        (
            nine.n(),
            nine.p(),
            nine.state_names().len(),
            nine.noise_names().len()
        ),
        (9, 6, 9, 6)
    );
    let p0 = m.p0(&[1.0, 1.0, 2.0, 0.1, 0.1, 0.2, 1e-3, 1e-3, 5e-3]);
    assert_eq!(p0[(2, 2)], 4.0);
    assert!((p0[(9, 9)].sqrt() - 2e-3 * 9.80665).abs() < 1e-15);
    // Gyro turn-on σ defaults to the stationary σ (10 deg/hr).
    assert!((p0[(12, 12)].sqrt() - 10f64.to_radians() / 3600.0).abs() < 1e-18);
    assert!((p0[(15, 15)].sqrt() - 300e-6).abs() < 1e-18);
    assert!(InsModel::new("bad name", InsOptions::default(), uneven_imu()).is_err());
}

// ---------------------------------------------------------------------------------------------
// IMU datasheet conversion.

#[test]
fn datasheet_values_convert_to_si_psd() {
    let imu = uneven_imu();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-14 * b.abs();
    // VRW 0.05 m/s/√hr → √Q = 0.05/60 m/s/√s, Q = 6.944e-7 m²/s³ (the Schuler scenario's).
    assert!(close(imu.accel[0].noise_density, 0.05 / 60.0));
    assert!((imu.accel[0].noise_density.powi(2) - 6.944e-7).abs() < 1e-10);
    // 150 µg/√Hz → 150e-6 · 9.80665 m/s/√s.
    assert!(close(imu.accel[1].noise_density, 150e-6 * 9.80665));
    // ARW 0.3 deg/√hr → 0.3/60 · π/180 rad/√s, Q = 7.615e-9 rad²/s.
    assert!(close(imu.gyro[1].noise_density, 0.3 / 60.0 * PI / 180.0));
    assert!((imu.gyro[1].noise_density.powi(2) - 7.615e-9).abs() < 1e-12);
    // 0.004 deg/s/√Hz → 0.004 · π/180 rad/√s.
    assert!(close(imu.gyro[0].noise_density, 0.004 * PI / 180.0));
    // Gauss–Markov 0.5 mg, τ = 300 s: Q = 2σ²/τ; the z override τ = 20 min.
    let s = 0.5e-3 * 9.80665;
    assert!(close(imu.accel[0].bias.psd(), 2.0 * s * s / 300.0));
    assert!(close(imu.accel[2].bias.beta(), 1.0 / 1200.0));
    // A rate random walk 0.1 deg/hr/√hr → 0.1 · (π/180)/3600/60 rad/s/√s.
    let mut sheet = ImuDatasheet::default();
    sheet.accel.all.noise_density = q(50.0, "ug/sqrt(Hz)");
    sheet.gyro.all.noise_density = q(0.3, "deg/sqrt(hr)");
    sheet.gyro.all.bias_rw_density = q(0.1, "deg/hr/sqrt(hr)");
    sheet.gyro.all.turn_on_sigma = q(5.0, "deg/hr");
    sheet.gyro.all.bias_tau = q(f64::INFINITY, "s");
    let imu = ImuSpec::from_datasheet(&sheet, "imu").unwrap();
    match imu.gyro[0].bias {
        truthsim::ins::BiasModel::RandomWalk { density } => {
            assert!(close(density, 0.1 * PI / 180.0 / 3600.0 / 60.0))
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(imu.gyro[0].bias.beta(), 0.0);
    assert!(close(imu.gyro[2].turn_on_sigma, 5f64.to_radians() / 3600.0));
    assert_eq!(imu.accel[0].turn_on_sigma, 0.0);
    assert!(
        imu.notes
            .iter()
            .any(|n| n.starts_with("imu.gyro.bias_rw_density: 0.1 deg/hr/sqrt(hr) =")),
        "{:?}",
        imu.notes
    );
}

fn sheet_error(edit: impl FnOnce(&mut ImuDatasheet)) -> truthsim::error::InputError {
    let mut sheet = ImuDatasheet::default();
    sheet.accel.all.noise_density = q(50.0, "ug/sqrt(Hz)");
    sheet.gyro.all.noise_density = q(0.3, "deg/sqrt(hr)");
    edit(&mut sheet);
    ImuSpec::from_datasheet(&sheet, "imu").unwrap_err()
}

#[test]
fn imu_units_of_the_wrong_dimension_are_rejected_with_the_key() {
    let e = sheet_error(|s| s.gyro.all.noise_density = q(10.0, "deg/hr"));
    assert_eq!(e.key, "imu.gyro.noise_density");
    assert!(
        e.reason.contains("dimension") && e.reason.contains("angle random walk"),
        "{e}"
    );
    // Without a finite τ a stationary σ is refused (a σ needs a τ).
    let e = sheet_error(|s| s.accel.axes[2].bias_sigma = q(0.1, "m/s^2"));
    assert_eq!(e.key, "imu.accel.z.bias_sigma");
    assert!(e.reason.contains("finite bias_tau"), "{e}");
    // A per-axis override of the wrong dimension names the axis.
    let e = sheet_error(|s| {
        s.accel.all.bias_sigma = q(0.1, "mg");
        s.accel.axes[2].bias_sigma = q(0.1, "m/s");
        s.accel.all.bias_tau = q(100.0, "s");
    });
    assert_eq!(e.key, "imu.accel.z.bias_sigma");
    assert!(e.reason.contains("dimension"), "{e}");
    let e = sheet_error(|s| s.accel.all.bias_tau = q(5.0, "m"));
    assert_eq!(e.key, "imu.accel.bias_tau");
    let e = sheet_error(|s| s.gyro.axes[0].bias_rw_density = q(0.1, "deg/sqrt(hr)"));
    assert_eq!(e.key, "imu.gyro.x.bias_rw_density");
    assert!(e.reason.contains("dimension"), "{e}");
    let e = sheet_error(|s| s.gyro.all.scale_factor_sigma = q(100.0, "deg"));
    assert_eq!(e.key, "imu.gyro.scale_factor_sigma");
    let e = sheet_error(|s| s.gyro.all.noise_density = None);
    assert_eq!(e.key, "imu.gyro.noise_density");
    let e = sheet_error(|s| s.gyro.all.noise_density = q(-1.0, "deg/sqrt(hr)"));
    assert!(e.reason.contains(">= 0"), "{e}");
    let e = sheet_error(|s| s.gyro.all.noise_density = q(1.0, "furlong"));
    assert!(e.reason.contains("bad unit"), "{e}");
    let e = sheet_error(|s| {
        s.gyro.all.bias_tau = q(100.0, "s");
        s.gyro.all.bias_rw_density = q(0.1, "deg/hr/sqrt(hr)");
    });
    assert_eq!(e.key, "imu.gyro.bias_rw_density");
    let e = sheet_error(|s| s.gyro.all.bias_tau = q(100.0, "s"));
    assert!(e.reason.contains("bias_sigma"), "{e}");
    assert!(Quantity::parse("0.3").is_err());
    assert_eq!(
        Quantity::parse(" 0.3  deg/sqrt(hr) ").unwrap(),
        Quantity::new(0.3, "deg/sqrt(hr)")
    );
}

// ---------------------------------------------------------------------------------------------
// Trajectories.

/// The test's own specific force: f = v̇ + (2ω_ie + ω_en) × v − g.
fn f_expected(lat: f64, h: f64, v: [f64; 3], vdot: [f64; 3]) -> [f64; 3] {
    let (rn, re) = radii_c(c(lat));
    let (rn, re) = (rn.re + h, re.re + h);
    let w = [
        2.0 * OMEGA_WGS84 * lat.cos() + v[1] / re,
        -v[0] / rn,
        -2.0 * OMEGA_WGS84 * lat.sin() - v[1] * lat.tan() / re,
    ];
    let cr = [
        w[1] * v[2] - w[2] * v[1],
        w[2] * v[0] - w[0] * v[2],
        w[0] * v[1] - w[1] * v[0],
    ];
    let g = gamma_c(c(lat), c(h)).re;
    [vdot[0] + cr[0], vdot[1] + cr[1], vdot[2] + cr[2] - g]
}

/// Central differences of the rows against the mechanization: L̇, λ̇ from v, f from v̇.
/// `f_tol` (m/s²) and `p_tol` (rad/s) are the central differences' truncation errors.
fn check_consistency(tr: &Trajectory, f_tol: f64, p_tol: f64, what: &str) {
    let s = tr.samples();
    let mut worst_f = 0.0f64;
    let mut worst_p = 0.0f64;
    for k in 1..s.len() - 1 {
        let (a, b, m) = (&s[k - 1], &s[k + 1], &s[k]);
        let dt = b.t_s - a.t_s;
        let vdot = [0, 1, 2].map(|i| (b.v_ned[i] - a.v_ned[i]) / dt);
        let f = f_expected(m.lat_rad, m.h_m, m.v_ned, vdot);
        for (x, y) in f.iter().zip(m.f_ned) {
            worst_f = worst_f.max((x - y).abs());
        }
        let (rn, re) = radii_c(c(m.lat_rad));
        let ldot = m.v_ned[0] / (rn.re + m.h_m);
        let londot = m.v_ned[1] / ((re.re + m.h_m) * m.lat_rad.cos());
        let dlon = (b.lon_rad - a.lon_rad + PI).rem_euclid(2.0 * PI) - PI;
        worst_p = worst_p
            .max(((b.lat_rad - a.lat_rad) / dt - ldot).abs())
            .max((dlon / dt - londot).abs());
        assert_eq!(m.h_m, s[0].h_m, "{what}: level");
        assert_eq!(m.v_ned[2], 0.0);
    }
    println!(
        "{what}: worst |f − f(mechanization)| {worst_f:.1e} m/s², worst position-rate error {worst_p:.1e} rad/s"
    );
    assert!(worst_f <= f_tol, "{what}: {worst_f:e}");
    assert!(worst_p <= p_tol, "{what}: {worst_p:e}");
}

#[test]
fn generated_trajectories_are_consistent_with_the_mechanization() {
    // Stationary: f = [0, 0, −γ] exactly.
    let st = stationary(45.0, 120.0, [1.0, 2.0, 3.0], 5.0);
    let g = geodesy::gravity(deg(45.0), 120.0).gamma_mps2;
    for s in st.samples() {
        assert_eq!(s.f_ned, [0.0, 0.0, -g]);
        assert_eq!((s.lat_rad, s.yaw_rad), (deg(45.0), deg(3.0)));
    }
    check_consistency(&st, 1e-13, 1e-13, "stationary");
    // Straight: v̇ = 0, so the central differences are exact up to rounding.
    check_consistency(&straight(), 1e-12, 1e-13, "straight");
    // Turn at 0.01 s rows: the central difference of v errs by (ω dt)²/6 · Vω ≈ 2e-7 m/s².
    let fine = Builtin::Turn(Turn {
        lat_rad: deg(52.0),
        lon_rad: deg(179.99),
        h_m: 300.0,
        speed_mps: 80.0,
        heading_rad: deg(-170.0),
        size: TurnSize::RadiusM(1500.0),
        duration_s: 10.0,
        dt_s: 0.01,
    })
    .generate()
    .unwrap();
    // and L, λ by (dt²/6)·Vω²/R ≈ 6e-13 rad/s.
    check_consistency(&fine, 1e-6, 2e-12, "turn");
    // Coordinated: no side force in body axes; bank ≈ atan(Vω/g); the heading advances by ωt.
    let t = turn();
    let w: f64 = 80.0 / 1500.0;
    for s in t.samples() {
        let cnb = dcm_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad);
        let f_b_y = cnb[0][1] * s.f_ned[0] + cnb[1][1] * s.f_ned[1] + cnb[2][1] * s.f_ned[2];
        assert!(f_b_y.abs() < 1e-12, "side force {f_b_y}");
        assert!((s.roll_rad / (80.0 * w / 9.81).atan() - 1.0).abs() < 1e-2);
        let turned = s.yaw_rad - deg(10.0) - w * s.t_s;
        assert!((turned - 2.0 * PI * (turned / (2.0 * PI)).round()).abs() < 1e-12);
        assert!(
            s.lon_rad.abs() <= PI,
            "longitude wrapped across the antimeridian"
        );
    }
    assert!(
        t.samples().iter().any(|s| s.lon_rad < 0.0) && t.samples().iter().any(|s| s.lon_rad > 0.0)
    );
    // Left turns bank left.
    let left = Builtin::Turn(Turn {
        lat_rad: 0.5,
        lon_rad: 0.0,
        h_m: 0.0,
        speed_mps: 50.0,
        heading_rad: 0.0,
        size: TurnSize::RateRps(-0.1),
        duration_s: 5.0,
        dt_s: 1.0,
    });
    assert!(left.generate().unwrap().samples()[1].roll_rad < 0.0);
}

fn three_rows() -> Trajectory {
    let row = |t: f64, lat: f64, yaw: f64, vn: f64| Sample {
        t_s: t,
        lat_rad: deg(lat),
        lon_rad: deg(-179.5 + t),
        h_m: 10.0 * t,
        v_ned: [vn, 0.0, 0.0],
        roll_rad: 0.0,
        pitch_rad: deg(1.0),
        yaw_rad: deg(yaw),
        f_ned: [0.0, 0.0, -9.8],
    };
    Trajectory::new(
        vec![
            row(0.0, 10.0, 179.0, 1.0),
            row(2.0, 10.2, -179.0, 3.0),
            row(4.0, 10.4, -175.0, 3.0),
        ],
        Origin::Builtin {
            kind: "test".into(),
        },
    )
    .unwrap()
}

#[test]
fn interpolation_is_linear_per_column_with_wrapping_angles_unwrapped() {
    let t = three_rows();
    // At the rows: the rows exactly.
    for s in t.samples() {
        assert_eq!(t.at(s.t_s).unwrap(), *s);
    }
    let mid = t.at(1.0).unwrap();
    assert!((mid.lat_rad - deg(10.1)).abs() < 1e-15);
    assert!(
        (mid.yaw_rad - PI).abs() < 1e-14,
        "179° → −179° goes through 180°, got {}",
        mid.yaw_rad.to_degrees()
    );
    assert_eq!(mid.v_ned[0], 2.0);
    assert_eq!(mid.h_m, 10.0);
    assert!((mid.lon_rad.to_degrees() - (-178.5)).abs() < 1e-12);
    let q3 = t.at(3.0).unwrap();
    assert!((q3.yaw_rad.to_degrees() + 177.0).abs() < 1e-12);
    // Euler rates: the slope of the interval [t_i, t_{i+1}) holding t; the last row uses the last.
    let r0 = t.euler_rates_at(0.5).unwrap();
    assert!((r0[2] - deg(1.0)).abs() < 1e-15 && r0[0] == 0.0 && r0[1] == 0.0);
    assert!((t.euler_rates_at(2.0).unwrap()[2] - deg(2.0)).abs() < 1e-15);
    assert!((t.euler_rates_at(4.0).unwrap()[2] - deg(2.0)).abs() < 1e-15);
    // The span, with a 1e-9 s tolerance.
    assert!(t.at(4.0 + 1e-12).is_some() && t.at(-1e-12).is_some());
    assert!(t.at(4.001).is_none() && t.at(-0.001).is_none() && t.at(f64::NAN).is_none());
    assert!(t.require_covers(4.0).is_ok());
}

#[test]
fn csv_round_trip() {
    let tr = turn();
    let text = tr.to_csv_string(AngleUnit::Rad);
    assert!(
        text.lines()
            .nth(1)
            .unwrap()
            .starts_with("t_s,lat_rad,lon_rad,h_m,vn,ve,vd,roll_rad,pitch_rad,yaw_rad,fn,fe,fd")
    );
    let back = Trajectory::parse_csv("turn.csv", &text).unwrap();
    assert_eq!(
        back.samples(),
        tr.samples(),
        "radians read back bit for bit"
    );
    let deg_text = tr.to_csv_string(AngleUnit::Deg);
    let back = Trajectory::parse_csv("turn_deg.csv", &deg_text).unwrap();
    for (a, b) in back.samples().iter().zip(tr.samples()) {
        for (x, y) in [
            (a.lat_rad, b.lat_rad),
            (a.lon_rad, b.lon_rad),
            (a.roll_rad, b.roll_rad),
            (a.yaw_rad, b.yaw_rad),
        ] {
            assert!((x - y).abs() <= 4e-16 * y.abs().max(1.0));
        }
        assert_eq!((a.t_s, a.v_ned, a.f_ned), (b.t_s, b.v_ned, b.f_ned));
    }
    // Through a file, with extra columns, another column order, comments and blank lines.
    let dir = std::env::temp_dir().join(format!("truthsim-ins-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("t.csv");
    tr.write_csv(&path, AngleUnit::Rad).unwrap();
    let read = Trajectory::read_csv(&path).unwrap();
    assert_eq!(read.samples(), tr.samples());
    let odd = "# a comment\n\nyaw_deg,t_s,note,lat_deg,lon_deg,h_m,vn,ve,vd,roll_deg,pitch_deg,fn,fe,fd\n\
               90,0,start,45,7,100,0,10,0,0,0,0,0,-9.8\n\
               # mid\n\
               90,1,end,45,7,100,0,10,0,0,0,0,0,-9.8\n";
    let t = Trajectory::parse_csv("odd.csv", odd).unwrap();
    assert_eq!(t.samples().len(), 2);
    assert_eq!(t.samples()[1].yaw_rad, 90f64.to_radians());
    assert_eq!(t.samples()[1].v_ned, [0.0, 10.0, 0.0]);
    match t.origin() {
        Origin::File { lines, .. } => assert_eq!(lines, &vec![4, 6]),
        o => panic!("{o:?}"),
    }
    std::fs::remove_dir_all(&dir).ok();
}

const HEADER: &str = "t_s,lat_deg,lon_deg,h_m,vn,ve,vd,roll_deg,pitch_deg,yaw_deg,fn,fe,fd";

fn csv_error(body: &str) -> truthsim::error::InputError {
    Trajectory::parse_csv("bad.csv", body).unwrap_err()
}

#[test]
fn bad_trajectory_csv_names_file_line_and_column() {
    let row = |t: &str| format!("{t},45,7,100,0,10,0,0,0,90,0,0,-9.8");
    let ok = format!("{HEADER}\n{}\n{}\n", row("0"), row("1"));
    assert!(Trajectory::parse_csv("ok.csv", &ok).is_ok());
    // Missing column.
    let e = csv_error(&format!(
        "{}\n{}\n",
        HEADER.replace(",vd", ""),
        "0,45,7,100,0,10,0,0,90,0,0,-9.8"
    ));
    assert_eq!(
        (e.file.as_str(), e.key.as_str()),
        ("bad.csv", "line 1 (header), column vd")
    );
    assert!(e.reason.contains("missing column `vd`"), "{e}");
    let e = csv_error(&format!("{}\n", HEADER.replace("yaw_deg", "heading")));
    assert!(
        e.key.contains("column yaw_rad") && e.reason.contains("`yaw_rad` or `yaw_deg`"),
        "{e}"
    );
    // Both units of one angle.
    let e = csv_error(&format!("{HEADER},lat_rad\n"));
    assert!(
        e.key.contains("column lat_deg") && e.reason.contains("both"),
        "{e}"
    );
    // Non-increasing time (line numbers count comments and blank lines).
    let e = csv_error(&format!(
        "# c\n{HEADER}\n{}\n\n{}\n{}\n",
        row("0"),
        row("1"),
        row("1")
    ));
    assert_eq!(e.key, "line 6, column t_s");
    assert!(
        e.reason.contains("strictly increasing") && e.reason.contains("(line 5)"),
        "{e}"
    );
    let e = csv_error(&format!("{HEADER}\n{}\n{}\n", row("2"), row("1")));
    assert_eq!(e.key, "line 3, column t_s");
    // NaN, infinity and text.
    let e = csv_error(&format!(
        "{HEADER}\n{}\n{}\n",
        row("0"),
        "1,45,7,100,0,NaN,0,0,0,90,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 3, column ve");
    assert!(e.reason.contains("finite"), "{e}");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,100,0,10,0,0,0,90,0,0,inf"
    ));
    assert_eq!(e.key, "line 2, column fd");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,100,0,ten,0,0,0,90,0,0,-9.8"
    ));
    assert!(
        e.key == "line 2, column ve" && e.reason.contains("not a number"),
        "{e}"
    );
    // Angles out of range, by the column's own name and unit.
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,95,7,100,0,10,0,0,0,90,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 2, column lat_deg");
    assert!(
        e.reason.contains("out of range") && e.reason.contains("latitude"),
        "{e}"
    );
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,90,7,100,0,10,0,0,0,90,0,0,-9.8"
    ));
    assert!(e.reason.contains("poles"), "{e}");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,100,0,10,0,0,91,90,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 2, column pitch_deg");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,100,0,10,0,-181,0,90,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 2, column roll_deg");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,100,0,10,0,0,0,400,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 2, column yaw_deg");
    let e = csv_error(
        "t_s,lat_rad,lon_rad,h_m,vn,ve,vd,roll_rad,pitch_rad,yaw_rad,fn,fe,fd\n0,1.6,0,0,0,0,0,0,0,0,0,0,-9.8\n",
    );
    assert_eq!(e.key, "line 2, column lat_rad");
    let e = csv_error(&format!(
        "{HEADER}\n{}\n",
        "0,45,7,-2e4,0,10,0,0,0,90,0,0,-9.8"
    ));
    assert_eq!(e.key, "line 2, column h_m");
    // Field count, too few rows, empty.
    let e = csv_error(&format!("{HEADER}\n{}\n", "0,45,7,100,0,10,0,0,0,90,0,0"));
    assert!(
        e.key == "line 2" && e.reason.contains("12") && e.reason.contains("13"),
        "{e}"
    );
    let e = csv_error(&format!("{HEADER}\n{}\n", row("0")));
    assert!(e.reason.contains("at least 2"), "{e}");
    let e = csv_error("# nothing\n");
    assert!(e.reason.contains("empty") && e.file == "bad.csv", "{e}");
    // Shorter than the scenario, or starting late.
    let tr = Trajectory::parse_csv(
        "short.csv",
        &format!("{HEADER}\n{}\n{}\n", row("0"), row("100")),
    )
    .unwrap();
    assert!(tr.require_covers(100.0).is_ok());
    let e = tr.require_covers(200.0).unwrap_err();
    assert_eq!(
        (e.file.as_str(), e.key.as_str()),
        ("short.csv", "line 3, column t_s")
    );
    assert!(
        e.reason.contains("shorter than the scenario") && e.reason.contains("200"),
        "{e}"
    );
    let late = Trajectory::parse_csv(
        "late.csv",
        &format!("{HEADER}\n{}\n{}\n", row("5"), row("100")),
    )
    .unwrap();
    let e = late.require_covers(50.0).unwrap_err();
    assert_eq!(e.key, "line 2, column t_s");
    let e = straight().require_covers(1e4).unwrap_err();
    assert_eq!(e.key, "trajectory.duration_s");
    // A missing file names it.
    let e = Trajectory::read_csv(std::path::Path::new("/nonexistent/traj.csv")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/traj.csv"), "{e}");
    assert_eq!(e.exit_code(), 2);
}

#[test]
fn bad_generator_parameters_name_the_key() {
    let base = Turn {
        lat_rad: 0.5,
        lon_rad: 0.0,
        h_m: 0.0,
        speed_mps: 50.0,
        heading_rad: 0.0,
        size: TurnSize::RadiusM(100.0),
        duration_s: 10.0,
        dt_s: 1.0,
    };
    let err = |t: Turn| Builtin::Turn(t).generate().unwrap_err().key;
    assert_eq!(
        err(Turn {
            size: TurnSize::RadiusM(0.0),
            ..base.clone()
        }),
        "trajectory.radius_m"
    );
    assert_eq!(
        err(Turn {
            size: TurnSize::RateRps(f64::NAN),
            ..base.clone()
        }),
        "trajectory.rate_rps"
    );
    assert_eq!(
        err(Turn {
            speed_mps: 0.0,
            ..base.clone()
        }),
        "trajectory.speed_mps"
    );
    assert_eq!(
        err(Turn {
            lat_rad: 1.6,
            ..base.clone()
        }),
        "trajectory.lat_rad"
    );
    assert_eq!(
        err(Turn {
            duration_s: -1.0,
            ..base.clone()
        }),
        "trajectory.duration_s"
    );
    assert_eq!(
        err(Turn {
            dt_s: 0.0,
            ..base.clone()
        }),
        "trajectory.dt_s"
    );
    assert_eq!(
        err(Turn {
            h_m: 1e7,
            ..base.clone()
        }),
        "trajectory.h_m"
    );
    // Flying north into the pole.
    let e = Builtin::Straight(Straight {
        lat_rad: deg(89.9),
        lon_rad: 0.0,
        h_m: 0.0,
        speed_mps: 300.0,
        heading_rad: 0.0,
        duration_s: 3600.0,
        dt_s: 10.0,
    })
    .generate()
    .unwrap_err();
    assert!(
        e.key == "trajectory.duration_s" && e.reason.contains("pole"),
        "{e}"
    );
    // The last row lands on the duration.
    let t = Builtin::Turn(Turn {
        duration_s: 10.5,
        ..base
    })
    .generate()
    .unwrap();
    assert_eq!(t.end_s(), 10.5);
    assert_eq!(t.samples().len(), 12);
}
