//! Analytic mean/covariance propagation: closed forms, discrete vs continuous (ODE) routes, steady state, cross-epoch covariance, long horizons.

use faer::Mat;
use truthsim::discrete::{DiscreteModel, QdMethod};
use truthsim::linalg::{covrel, normrel, psd_factor};
use truthsim::model::{Evaluate, KnownInput, LinearModel, Profile, TimeGrid};
use truthsim::propagate::{
    OdeOptions, Propagator, continuous_on_grid, cross_covariance, lyapunov, propagate,
    steady_state, transition,
};

use crate::discretization::{Lcg, diag, example_4_18, lti_grid, mat, model, parts, schuler_f};

fn discretize(m: &LinearModel, grid: &TimeGrid) -> DiscreteModel {
    DiscreteModel::new(m, grid, QdMethod::Exact).expect("discretizes")
}

fn tight() -> OdeOptions {
    OdeOptions {
        rtol: 1e-11,
        atol: 1e-300,
        ..OdeOptions::default()
    }
}

/// Worst covariance-scaled disagreement of two routes over all epochs, and of the means
/// (relative to the state's standard deviation, or to |μ| when that is larger).
fn route_gap(a: &truthsim::propagate::Analytic, b: &truthsim::propagate::Analytic) -> (f64, f64) {
    assert_eq!(a.times.len(), b.times.len());
    let mut cov = 0.0_f64;
    let mut mean = 0.0_f64;
    for k in 0..a.times.len() {
        assert_eq!(a.times[k], b.times[k]);
        if (0..b.cov[k].nrows()).any(|i| b.cov[k][(i, i)] > 0.0) {
            cov = cov.max(covrel(a.cov[k].as_ref(), b.cov[k].as_ref()));
        }
        for i in 0..a.mean[k].len() {
            let scale = b.cov[k][(i, i)].sqrt().max(b.mean[k][i].abs());
            if scale > 0.0 {
                mean = mean.max((a.mean[k][i] - b.mean[k][i]).abs() / scale);
            }
        }
    }
    (cov, mean)
}

// ------------------------------------------------------------------------------------------------
// Building-block closed forms (docs/scenario-format.md §3.8)
// ------------------------------------------------------------------------------------------------

#[test]
fn random_constant_keeps_p0() {
    let mut rng = Lcg::new(3);
    let a = Mat::from_fn(3, 3, |_, _| rng.next());
    let p0 = &a * a.transpose();
    let m = model(
        Mat::zeros(3, 3),
        Mat::zeros(3, 1),
        mat(&[vec![0.0]]),
        p0.clone(),
    );
    let grid = lti_grid(0.5, 200);
    let dm = discretize(&m, &grid);
    let an = propagate(&m, &grid, &dm);
    for p in &an.cov {
        assert_eq!(p, &p0);
    }
    let ode = continuous_on_grid(&m, &grid, tight()).unwrap();
    assert_eq!(ode.cov.last().unwrap(), &p0);
}

#[test]
fn random_walk_variance_grows_linearly() {
    // ARW 4.0 deg/√hr → σ = 4/60 deg/√s, PSD (4/60)² deg²/s; constant + random walk (Ex. 4.17).
    let q = (4.0f64 / 60.0).powi(2);
    let p0 = 0.3;
    let m = model(
        mat(&[vec![0.0]]),
        mat(&[vec![1.0]]),
        mat(&[vec![q]]),
        mat(&[vec![p0]]),
    );
    let grid = lti_grid(0.01, 5000);
    let an = propagate(&m, &grid, &discretize(&m, &grid));
    let ode = continuous_on_grid(&m, &grid, tight()).unwrap();
    for k in (0..=5000).step_by(250) {
        let t = grid.time(k);
        let want = p0 + q * t;
        // The recursion adds one rounding per step: its error bound grows like k·ε.
        let bound = 1e-15 + (k as f64) * f64::EPSILON;
        let e = (an.cov[k][(0, 0)] / want - 1.0).abs();
        assert!(e <= bound, "k {k}: {e:e} > {bound:e}");
        assert!((ode.cov[k][(0, 0)] / want - 1.0).abs() <= 1e-11, "k {k}");
    }
}

#[test]
fn gauss_markov_transient_and_steady_state() {
    for &(tau, p0, dt) in &[(60.0, 2.0, 1.0), (60.0, 0.0, 0.01), (5.0, 10.0, 0.5)] {
        let beta = 1.0 / tau;
        let q = 2.0 * beta * 0.25; // P∞ = 0.25
        let m = model(
            mat(&[vec![-beta]]),
            mat(&[vec![1.0]]),
            mat(&[vec![q]]),
            mat(&[vec![p0]]),
        );
        let steps = (5.0 * tau / dt) as usize;
        let grid = lti_grid(dt, steps);
        let an = propagate(&m, &grid, &discretize(&m, &grid));
        let ode = continuous_on_grid(&m, &grid, tight()).unwrap();
        let p_inf = q / (2.0 * beta);
        for k in (0..=steps).step_by((steps / 20).max(1)) {
            let t = grid.time(k);
            let want = p_inf + (p0 - p_inf) * (-2.0 * beta * t).exp();
            let bound = (1e-15 + (k as f64) * f64::EPSILON) * want.max(p_inf);
            assert!((an.cov[k][(0, 0)] - want).abs() <= bound, "τ {tau} k {k}");
            assert!(
                (ode.cov[k][(0, 0)] - want).abs() <= 1e-10 * want.max(p_inf),
                "τ {tau} k {k}"
            );
        }
        let ss = steady_state(&m).unwrap();
        assert!((ss[(0, 0)] / p_inf - 1.0).abs() <= 1e-15);
    }
}

#[test]
fn book_example_double_integrator_covariance() {
    // P_k = Σ Φ^j Qd Φ^jᵀ = q [[t³/3, t²/2], [t²/2, t]] exactly for the double integrator.
    let f = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    let m = model(
        f,
        mat(&[vec![0.0], vec![1.0]]),
        mat(&[vec![0.01]]),
        Mat::zeros(2, 2),
    );
    let grid = lti_grid(1.0, 100);
    let an = propagate(&m, &grid, &discretize(&m, &grid));
    for k in [1usize, 2, 10, 100] {
        let t = k as f64;
        let want =
            mat(&[vec![t * t * t / 3.0, t * t / 2.0], vec![t * t / 2.0, t]]) * faer::Scale(0.01);
        assert!(covrel(an.cov[k].as_ref(), want.as_ref()) <= 1e-13, "k {k}");
    }
}

#[test]
fn schuler_period_of_an_initial_tilt() {
    // Mean of an initial tilt φ0: φ(t) = φ0 cos ωt, v = −g φ0 sin(ωt)/ω, x = −g φ0 (1 − cos ωt)/ω²,
    // ω = √(g/R): period 2π√(R/g) ≈ 84.4 min.
    let (g0, r0): (f64, f64) = (9.81, 6.378e6);
    let omega = (g0 / r0).sqrt();
    let phi0 = 1e-3;
    let gm = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
    let mut p = parts(schuler_f(), gm, diag(&[0.0, 0.0]), Mat::zeros(3, 3));
    p.x0_mean = vec![0.0, 0.0, phi0];
    let m = LinearModel::new(p).unwrap();
    let grid = lti_grid(10.0, 2000);
    let an = propagate(&m, &grid, &discretize(&m, &grid));
    for k in (0..=2000).step_by(50) {
        let t = grid.time(k);
        let (c, s) = ((omega * t).cos(), (omega * t).sin());
        let want = [
            -g0 * phi0 * (1.0 - c) / (omega * omega),
            -g0 * phi0 * s / omega,
            phi0 * c,
        ];
        let scale = [2.0 * g0 * phi0 / (omega * omega), g0 * phi0 / omega, phi0];
        for i in 0..3 {
            assert!(
                (an.mean[k][i] - want[i]).abs() <= 1e-12 * scale[i],
                "k {k} state {i}"
            );
        }
    }
    // The period from the tilt's upward zero crossings.
    let phi: Vec<f64> = an.mean.iter().map(|m| m[2]).collect();
    let crossings: Vec<f64> = (1..phi.len())
        .filter(|&k| phi[k - 1] < 0.0 && phi[k] >= 0.0)
        .map(|k| {
            let (a, b) = (phi[k - 1], phi[k]);
            grid.time(k - 1) + 10.0 * a / (a - b)
        })
        .collect();
    assert!(crossings.len() >= 3);
    let period_min =
        (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64 / 60.0;
    assert!(
        (period_min - 84.39).abs() < 0.05,
        "Schuler period {period_min} min"
    );
    assert!((period_min * 60.0 / (std::f64::consts::TAU / omega) - 1.0).abs() < 1e-4);
}

#[test]
fn known_input_moves_the_mean() {
    // Double integrator under a constant commanded acceleration: x = u t²/2, v = u t (a
    // zero-order hold is exact for a constant u).
    let f = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    let b = mat(&[vec![0.0], vec![1.0]]);
    let mut p = parts(f, b.clone(), mat(&[vec![1e-4]]), diag(&[1.0, 0.1]));
    p.input = Some(KnownInput {
        b,
        u: vec![Profile::Constant(0.5)],
        names: vec!["a_cmd".into()],
    });
    let m = LinearModel::new(p).unwrap();
    let grid = lti_grid(0.1, 500);
    let an = propagate(&m, &grid, &discretize(&m, &grid));
    let ode = continuous_on_grid(&m, &grid, tight()).unwrap();
    for k in (0..=500).step_by(25) {
        let t = grid.time(k);
        assert!((an.mean[k][0] - 0.25 * t * t).abs() <= 1e-13 * (0.25 * t * t).max(1.0));
        assert!((an.mean[k][1] - 0.5 * t).abs() <= 1e-13 * (0.5 * t).max(1.0));
    }
    let (cov_gap, mean_gap) = route_gap(&an, &ode);
    assert!(
        cov_gap <= 1e-9 && mean_gap <= 1e-9,
        "{cov_gap:e} {mean_gap:e}"
    );
}

// ------------------------------------------------------------------------------------------------
// Discrete route vs the continuous route
// ------------------------------------------------------------------------------------------------

/// The LTI systems of the chapter (`docs/scenario-format.md` §6) with realistic noise,
/// as (name, model, dt, steps).
fn chapter_models() -> Vec<(&'static str, LinearModel, f64, usize)> {
    let mut out = Vec::new();
    let di = mat(&[vec![0.0, 1.0], vec![0.0, 0.0]]);
    out.push((
        "double_integrator",
        model(
            di,
            mat(&[vec![0.0], vec![1.0]]),
            mat(&[vec![0.01]]),
            diag(&[1.0, 0.1]),
        ),
        1.0,
        50,
    ));
    let (w0, zeta) = (0.1, 0.7);
    out.push((
        "gm2",
        model(
            mat(&[vec![0.0, 1.0], vec![-w0 * w0, -2.0 * zeta * w0]]),
            mat(&[vec![0.0], vec![1.0]]),
            mat(&[vec![4.0 * zeta * w0.powi(3)]]),
            diag(&[2.0, 0.0]),
        ),
        0.5,
        400,
    ));
    let gi = mat(&[vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]]);
    out.push((
        "schuler_ins",
        model(
            schuler_f(),
            gi,
            diag(&[2.5e-5, 8.5e-10]),
            diag(&[100.0, 0.01, 1e-8]),
        ),
        10.0,
        1000,
    ));
    let f16 = mat(&[
        vec![0.0, 1.0, 0.0, 0.0],
        vec![0.0, 0.0, -9.81, 1.0],
        vec![0.0, 1.0 / 6.378e6, 0.0, 0.0],
        vec![0.0; 4],
    ]);
    let g16 = mat(&[
        vec![0.0, 0.0],
        vec![1.0, 0.0],
        vec![0.0, 1.0],
        vec![0.0, 0.0],
    ]);
    out.push((
        "ex4_16_bias",
        model(
            f16,
            g16,
            diag(&[2.5e-5, 8.5e-10]),
            diag(&[1.0, 0.01, 1e-6, 4e-4]),
        ),
        1.0,
        600,
    ));
    let f17 = mat(&[
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
        vec![0.0, 0.0, 0.0],
    ]);
    out.push((
        "ex4_17_rw_bias",
        model(
            f17,
            mat(&[vec![0.0], vec![0.0], vec![1.0]]),
            mat(&[vec![1e-6]]),
            diag(&[4.0, 0.25, 1e-4]),
        ),
        0.1,
        1000,
    ));
    out
}

#[test]
fn discrete_and_continuous_routes_agree_on_the_chapter_models() {
    for (name, m, dt, steps) in chapter_models() {
        let grid = lti_grid(dt, steps);
        let an = propagate(&m, &grid, &discretize(&m, &grid));
        let ode = continuous_on_grid(&m, &grid, tight()).unwrap();
        let (cov_gap, mean_gap) = route_gap(&an, &ode);
        println!("{name:18} cov gap {cov_gap:.2e}, mean gap {mean_gap:.2e}");
        // The discrete route is exact to ~1e-15 per step; the ODE's global error is a modest
        // multiple of its rtol = 1e-11.
        assert!(cov_gap <= 1e-9, "{name}: {cov_gap:e}");
        assert!(mean_gap <= 1e-9, "{name}: {mean_gap:e}");
        // And tolerance-proportional: a 100× looser ODE is further away.
        let loose = continuous_on_grid(
            &m,
            &grid,
            OdeOptions {
                rtol: 1e-7,
                ..tight()
            },
        )
        .unwrap();
        assert!(route_gap(&an, &loose).0 <= 1e-5, "{name}");
    }
}

#[test]
fn time_varying_discrete_route_converges_to_the_continuous_one() {
    // Example 4.18: the discrete route holds F per sub-step; against the continuous truth its
    // error falls ×2 (left) and ×4 (midpoint) per halving of h.
    let m = example_4_18();
    let grid_of = |eval, subs| TimeGrid::new(1.0, 20.0, eval, subs).unwrap();
    let ode = continuous_on_grid(&m, &grid_of(Evaluate::Left, 1), tight()).unwrap();
    for (eval, order) in [(Evaluate::Left, 2.0), (Evaluate::Midpoint, 4.0)] {
        let mut errs = Vec::new();
        for subs in [5usize, 10, 20, 40] {
            let grid = grid_of(eval, subs);
            let an = propagate(&m, &grid, &discretize(&m, &grid));
            errs.push(route_gap(&an, &ode).0);
        }
        for w in errs.windows(2) {
            let r = w[0] / w[1];
            assert!(
                (r / order - 1.0).abs() < 0.1,
                "{eval:?}: ratio {r} ({errs:?})"
            );
        }
        println!("{eval:?}: covariance gap to the ODE at m = 5..40: {errs:?}");
        if eval == Evaluate::Midpoint {
            // docs/models.md §5: with m = 20 midpoint sub-steps P agrees to a few 1e-7.
            assert!(errs[2] < 1e-6);
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Steady state
// ------------------------------------------------------------------------------------------------

#[test]
fn steady_state_solves_lyapunov_and_is_the_limit_of_the_recursion() {
    let mut rng = Lcg::new(5);
    let n = 6;
    let mut f = Mat::from_fn(n, n, |_, _| 0.5 * rng.next());
    for i in 0..n {
        f[(i, i)] -= 2.0;
    }
    let g = Mat::from_fn(n, 2, |_, _| rng.next());
    let cases = vec![
        chapter_models().remove(1).1, // gm2
        model(f, g, diag(&[1.0, 0.3]), Mat::zeros(n, n)),
    ];
    for m in cases {
        let p = steady_state(&m).unwrap();
        let w = m.gqgt();
        let fp = m.f0() * &p;
        let res = &fp + fp.transpose() + &w;
        let scale =
            truthsim::linalg::norm_max(fp.as_ref()).max(truthsim::linalg::norm_max(w.as_ref()));
        assert!(truthsim::linalg::norm_max(res.as_ref()) <= 1e-14 * scale);
        // Long enough for e^{2 λ_max t} ≈ 1e-30.
        let grid = lti_grid(1.0, 1200);
        let dm = discretize(&m, &grid);
        let mut prop = Propagator::new(&dm, &vec![0.0; m.n()], m.p0().as_ref());
        while prop.advance() {}
        assert!(covrel(prop.cov().as_ref(), p.as_ref()) <= 1e-12);
    }
}

#[test]
fn steady_state_needs_a_hurwitz_lti_model() {
    for (name, m, _, _) in chapter_models() {
        if name != "gm2" {
            assert!(steady_state(&m).is_err(), "{name} has no steady state");
        }
    }
    assert!(lyapunov(mat(&[vec![0.1]]).as_ref(), mat(&[vec![1.0]]).as_ref()).is_err());
    let e = steady_state(&example_4_18()).unwrap_err();
    assert!(e.reason.contains("time-varying"));
}

// ------------------------------------------------------------------------------------------------
// Cross-epoch covariance, streaming, long horizons
// ------------------------------------------------------------------------------------------------

#[test]
fn cross_covariance_is_transition_times_p() {
    // Stationary GM: Cov(x_j, x_i) = e^{−β(t_j − t_i)} P∞.
    let beta = 0.1;
    let q = 2.0 * beta;
    let m = model(
        mat(&[vec![-beta]]),
        mat(&[vec![1.0]]),
        mat(&[vec![q]]),
        mat(&[vec![1.0]]),
    );
    let grid = lti_grid(0.5, 100);
    let dm = discretize(&m, &grid);
    let an = propagate(&m, &grid, &dm);
    let c = cross_covariance(&dm, an.cov[10].as_ref(), 10, 70);
    assert!((c[(0, 0)] / (-beta * 30.0f64).exp() - 1.0).abs() <= 1e-13);
    assert_eq!(transition(&dm, 4, 4), Mat::<f64>::identity(1, 1));
    // Time-varying: the product of the steps in order.
    let m = example_4_18();
    let grid = TimeGrid::new(0.5, 5.0, Evaluate::Midpoint, 2).unwrap();
    let dm = discretize(&m, &grid);
    let want = &dm.step(4).phi * &dm.step(3).phi * &dm.step(2).phi;
    assert!(normrel(transition(&dm, 2, 5).as_ref(), want.as_ref()) <= 1e-15);
}

#[test]
fn streaming_propagator_matches_stored_history() {
    let m = example_4_18();
    let grid = TimeGrid::new(0.01, 2.0, Evaluate::Left, 1).unwrap();
    let dm = discretize(&m, &grid);
    let an = propagate(&m, &grid, &dm);
    assert_eq!(an.times.len(), 201);
    let mut prop = Propagator::new(&dm, m.x0_mean(), m.p0().as_ref());
    for k in 0..=200 {
        assert_eq!(prop.epoch(), k);
        assert_eq!(prop.cov(), an.cov[k]);
        assert_eq!(prop.mean(), an.mean[k].as_slice());
        prop.advance();
    }
    assert!(!prop.advance());
}

#[test]
fn long_horizon_stays_symmetric_psd_with_exact_zeros() {
    // Example 4.16 with an undriven bias of zero initial variance, 1e5 steps of 1 s (~20 Schuler
    // periods): P stays exactly symmetric, positive semi-definite, and the bias row stays 0.
    let f16 = mat(&[
        vec![0.0, 1.0, 0.0, 0.0],
        vec![0.0, 0.0, -9.81, 1.0],
        vec![0.0, 1.0 / 6.378e6, 0.0, 0.0],
        vec![0.0; 4],
    ]);
    let g16 = mat(&[
        vec![0.0, 0.0],
        vec![1.0, 0.0],
        vec![0.0, 1.0],
        vec![0.0, 0.0],
    ]);
    let m = model(
        f16,
        g16,
        diag(&[2.5e-5, 8.5e-10]),
        diag(&[1.0, 0.01, 1e-6, 0.0]),
    );
    let grid = lti_grid(1.0, 100_000);
    let dm = discretize(&m, &grid);
    let mut prop = Propagator::new(&dm, m.x0_mean(), m.p0().as_ref());
    loop {
        if prop.epoch().is_multiple_of(10_000) {
            let p = prop.cov();
            for j in 0..4 {
                assert_eq!(p[(3, j)], 0.0);
                assert_eq!(p[(j, 3)], 0.0);
            }
            for i in 0..4 {
                for j in 0..i {
                    assert_eq!(p[(i, j)], p[(j, i)]);
                }
            }
            psd_factor(p.as_ref()).expect("P stays PSD");
        }
        if !prop.advance() {
            break;
        }
    }
    // Position variance grows without bound (tilt and velocity random walks), but stays finite.
    assert!(prop.cov()[(0, 0)].is_finite() && prop.cov()[(0, 0)] > 1.0);
}

/// The one-walk joint blocks are bit for bit the pairwise `cross_covariance`.
#[test]
fn joint_cross_covariances_match_pairwise_bit_for_bit() {
    use truthsim::propagate::{cross_covariance, joint_cross_covariances, propagate};
    let m = example_4_18();
    let grid = TimeGrid::new(0.05, 20.0, Evaluate::Midpoint, 2).unwrap();
    let dm = discretize(&m, &grid);
    let an = propagate(&m, &grid, &dm);
    let steps = [250, 3, 400, 3, 0, 17, 399];
    let cross = joint_cross_covariances(&dm, &steps, |k| an.cov[k].as_ref());
    for &a in &steps {
        for &b in &steps {
            if a > b {
                continue;
            }
            let want = cross_covariance(&dm, an.cov[a].as_ref(), a, b);
            let got = cross.get(a, b);
            for i in 0..5 {
                for j in 0..5 {
                    assert_eq!(
                        got[(i, j)].to_bits(),
                        want[(i, j)].to_bits(),
                        "({a}, {b}) [{i}][{j}]"
                    );
                }
            }
        }
    }
}
