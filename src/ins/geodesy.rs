//! WGS-84 geodesy for the NED error model: the ellipsoid's constants, the meridian and
//! transverse radii of curvature and their derivatives in latitude, Somigliana normal gravity
//! with its second-order height correction and both partial derivatives, Earth rate and
//! transport rate resolved in NED.
//!
//! Everything is in SI (m, rad, s) and evaluated at a geodetic latitude `lat` and a height `h`
//! above the ellipsoid. The formulas and their sources are in `docs/ins.md` §2; this module does
//! no linearization of its own (that is `error_model`), it supplies the pieces.

/// WGS-84 semi-major axis a (m).
pub const A_M: f64 = 6_378_137.0;
/// WGS-84 flattening f = 1/298.257223563.
pub const FLATTENING: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared e² = f(2 − f).
pub const E2: f64 = FLATTENING * (2.0 - FLATTENING);
/// WGS-84 Earth rotation rate ω_ie (rad/s).
pub const EARTH_RATE_RPS: f64 = 7.292_115e-5;
/// WGS-84 geocentric gravitational constant GM (m³/s²), including the atmosphere.
pub const GM_M3PS2: f64 = 3.986_004_418e14;
/// Normal gravity at the equator γ_e (m/s²), NIMA TR8350.2 Table 3.4.
pub const GAMMA_EQUATOR_MPS2: f64 = 9.780_325_335_9;
/// Somigliana's constant k = (b γ_p)/(a γ_e) − 1, NIMA TR8350.2 Table 3.4.
pub const SOMIGLIANA_K: f64 = 0.001_931_852_652_41;
/// m = ω² a² b / GM, NIMA TR8350.2 Table 3.4.
pub const GRAVITY_M: f64 = 0.003_449_786_506_84;

/// Radii of curvature of the ellipsoid at a latitude, with their derivatives in latitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radii {
    /// Meridian radius R_N = a(1 − e²)/(1 − e² sin²L)^{3/2} (m).
    pub meridian_m: f64,
    /// Transverse (prime-vertical) radius R_E = a/(1 − e² sin²L)^{1/2} (m).
    pub transverse_m: f64,
    /// dR_N/dL (m/rad).
    pub d_meridian_dlat: f64,
    /// dR_E/dL (m/rad).
    pub d_transverse_dlat: f64,
}

/// The WGS-84 radii of curvature at geodetic latitude `lat` (rad).
///
/// # Algorithm
/// With w = 1 − e² sin²L: R_N = a(1 − e²) w^{−3/2}, R_E = a w^{−1/2}; since
/// dw/dL = −e² sin 2L, dR_N/dL = (3/2) a(1 − e²) e² sin 2L · w^{−5/2} and
/// dR_E/dL = (1/2) a e² sin 2L · w^{−3/2}.
///
/// # Correctness
/// Closed forms (Groves 2013 eqs. 2.105–2.106); the derivatives are checked against a
/// complex-step derivative in `tests/ins.rs`.
pub fn radii(lat: f64) -> Radii {
    let s = lat.sin();
    let sin2l = (2.0 * lat).sin();
    let w = 1.0 - E2 * s * s;
    let sw = w.sqrt();
    let meridian_m = A_M * (1.0 - E2) / (w * sw);
    let transverse_m = A_M / sw;
    Radii {
        meridian_m,
        transverse_m,
        d_meridian_dlat: 1.5 * meridian_m * E2 * sin2l / w,
        d_transverse_dlat: 0.5 * transverse_m * E2 * sin2l / w,
    }
}

/// Normal gravity magnitude with its partial derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gravity {
    /// γ(L, h) (m/s²), positive down.
    pub gamma_mps2: f64,
    /// ∂γ/∂L (m/s² per rad).
    pub d_gamma_dlat: f64,
    /// ∂γ/∂h (1/s²); ≈ −2γ/a, the source of the vertical channel's instability.
    pub d_gamma_dh: f64,
}

/// WGS-84 normal gravity at geodetic latitude `lat` (rad) and height `h_m` above the ellipsoid.
///
/// # Algorithm
/// Somigliana's closed form on the ellipsoid, γ₀(L) = γ_e (1 + k sin²L)/√(1 − e² sin²L), times
/// the second-order height correction of NIMA TR8350.2 eq. 4-3,
/// γ = γ₀ · [1 − (2/a)(1 + f + m − 2f sin²L) h + 3h²/a²]. With u = sin²L (du/dL = sin 2L):
/// dγ₀/du = γ_e [k w^{−1/2} + (1 + k u)(e²/2) w^{−3/2}], w = 1 − e² u;
/// ∂γ/∂L = sin 2L · (dγ₀/du · c(h) + γ₀ · 4f h/a), c(h) the bracket;
/// ∂γ/∂h = γ₀ [−(2/a)(1 + f + m − 2f u) + 6h/a²].
///
/// # Correctness
/// The constants are TR8350.2 Table 3.4's; γ(0°, 0) = γ_e exactly, γ(90°, 0) = γ_p =
/// 9.8321849378 to the table's digits, and both partials are checked against complex-step
/// derivatives of this same formula written independently in `tests/ins.rs`.
pub fn gravity(lat: f64, h_m: f64) -> Gravity {
    let s = lat.sin();
    let u = s * s;
    let sin2l = (2.0 * lat).sin();
    let w = 1.0 - E2 * u;
    let sw = w.sqrt();
    let gamma0 = GAMMA_EQUATOR_MPS2 * (1.0 + SOMIGLIANA_K * u) / sw;
    let dgamma0_du =
        GAMMA_EQUATOR_MPS2 * (SOMIGLIANA_K / sw + (1.0 + SOMIGLIANA_K * u) * 0.5 * E2 / (w * sw));
    let lin = (2.0 / A_M) * (1.0 + FLATTENING + GRAVITY_M - 2.0 * FLATTENING * u);
    let corr = 1.0 - lin * h_m + 3.0 * h_m * h_m / (A_M * A_M);
    Gravity {
        gamma_mps2: gamma0 * corr,
        d_gamma_dlat: sin2l * (dgamma0_du * corr + gamma0 * 4.0 * FLATTENING * h_m / A_M),
        d_gamma_dh: gamma0 * (-lin + 6.0 * h_m / (A_M * A_M)),
    }
}

/// Earth rate resolved in NED at latitude `lat`: ω_ie^n = Ω [cos L, 0, −sin L].
pub fn earth_rate_ned(lat: f64, omega_rps: f64) -> [f64; 3] {
    [omega_rps * lat.cos(), 0.0, -omega_rps * lat.sin()]
}

/// Transport rate ω_en^n = [v_E/(R_E + h), −v_N/(R_N + h), −v_E tan L/(R_E + h)] (rad/s).
pub fn transport_rate_ned(lat: f64, h_m: f64, v_ned: [f64; 3]) -> [f64; 3] {
    let r = radii(lat);
    let rho_n = r.meridian_m + h_m;
    let rho_e = r.transverse_m + h_m;
    [
        v_ned[1] / rho_e,
        -v_ned[0] / rho_n,
        -v_ned[1] * lat.tan() / rho_e,
    ]
}

/// The geodetic position rates of the mechanization: [L̇, λ̇, ḣ] =
/// [v_N/(R_N + h), v_E/((R_E + h) cos L), −v_D].
pub fn position_rates(lat: f64, h_m: f64, v_ned: [f64; 3]) -> [f64; 3] {
    let r = radii(lat);
    [
        v_ned[0] / (r.meridian_m + h_m),
        v_ned[1] / ((r.transverse_m + h_m) * lat.cos()),
        -v_ned[2],
    ]
}

/// Small 3-vector and 3×3 helpers shared by the INS modules.
pub(crate) mod v3 {
    /// a × b.
    pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    }

    /// [a×], the matrix with [a×] b = a × b.
    pub fn skew(a: [f64; 3]) -> [[f64; 3]; 3] {
        [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
    }

    /// A b.
    pub fn mat_vec(a: &[[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| a[i][0] * b[0] + a[i][1] * b[1] + a[i][2] * b[2])
    }

    /// Aᵀ b.
    pub fn mat_t_vec(a: &[[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| a[0][i] * b[0] + a[1][i] * b[1] + a[2][i] * b[2])
    }

    /// A B.
    pub fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut c = [[0.0; 3]; 3];
        for (i, row) in c.iter_mut().enumerate() {
            for (j, cij) in row.iter_mut().enumerate() {
                *cij = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    }

    /// a + b.
    pub fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
    }

    /// k a.
    pub fn scale(k: f64, a: [f64; 3]) -> [f64; 3] {
        [k * a[0], k * a[1], k * a[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gravity_at_equator_and_pole() {
        let eq = gravity(0.0, 0.0);
        assert_eq!(eq.gamma_mps2, GAMMA_EQUATOR_MPS2);
        let pole = gravity(std::f64::consts::FRAC_PI_2, 0.0);
        assert!((pole.gamma_mps2 - 9.832_184_937_8).abs() < 1e-9, "{pole:?}");
        // The free-air gradient is close to −2γ/a.
        assert!((eq.d_gamma_dh / (-2.0 * eq.gamma_mps2 / A_M) - 1.0).abs() < 0.01);
    }

    #[test]
    fn radii_at_equator() {
        let r = radii(0.0);
        assert_eq!(r.transverse_m, A_M);
        assert!((r.meridian_m - A_M * (1.0 - E2)).abs() < 1e-6);
        assert_eq!(r.d_meridian_dlat, 0.0);
    }
}
