"""Validating a NumPy simulator with truthsim: Farrell's Example 4.17 (1-D inertial INS with a
random-walk accelerometer bias, scenarios/ex4_17_rw_bias.toml).

Two simulators of the same model: one with the exact discrete noise covariance
Qd = ∫ Φ(s) G Q Gᵀ Φ(s)ᵀ ds, one with the first-order Qd ≈ G Q Gᵀ dt that so many simulators
ship. truthsim accepts the first and rejects the second (the one-step innovation tests see the
missing position/velocity noise that P0 hides).

    python python/examples/validate_ex4_17.py [path/to/ex4_17_rw_bias.toml]

Exit code 0 when the verdicts are as expected.
"""

import sys
from pathlib import Path

import numpy as np

import truthsim

HERE = Path(__file__).resolve().parent
SCENARIO = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE.parents[1] / "scenarios" / "ex4_17_rw_bias.toml"


def simulate(s: truthsim.Scenario, qd: np.ndarray, runs: int, seed: int) -> np.ndarray:
    """runs × (K + 1) × 3 states of x_{k+1} = Φ x_k + w_k, w_k ~ N(0, qd), x_0 ~ N(0, P0)."""
    dt, steps = s.dt, s.steps
    phi = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    p_b0 = 9.80665e-3**2  # sigma0 = 1 mg
    p0 = np.zeros((3, 3))
    p0[:2, :2] = [[1.0, 0.05], [0.05, 0.01]]
    p0[2, 2] = p_b0
    rng = np.random.default_rng(seed)
    x = np.empty((runs, steps + 1, 3))
    x[:, 0] = rng.standard_normal((runs, 3)) @ np.linalg.cholesky(p0).T
    # Qd of the first-order variant is singular: factor it by its eigenvalues.
    w, v = np.linalg.eigh(qd)
    factor = v * np.sqrt(np.clip(w, 0.0, None))
    for k in range(steps):
        x[:, k + 1] = x[:, k] @ phi.T + rng.standard_normal((runs, 3)) @ factor.T
    return x


def main() -> int:
    s = truthsim.Scenario.load(SCENARIO)
    assert s.states == ["dp", "dv", "db_a"], s.states
    dt, q = s.dt, 3e-5**2  # Q_w = (3e-5 m/s^2/sqrt(s))^2
    exact = q * np.array(
        [
            [dt**5 / 20, dt**4 / 8, dt**3 / 6],
            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
            [dt**3 / 6, dt**2 / 2, dt],
        ]
    )
    first_order = np.diag([0.0, 0.0, q * dt])
    # truthsim's own exact Qd of the first step, for comparison.
    print("Qd (truthsim, exact):\n", s.analytic().qd)

    verdicts = {}
    for name, qd in [("exact Qd", exact), ("first-order Qd", first_order)]:
        x = simulate(s, qd, runs=2000, seed=17)
        report = truthsim.check_samples(x, s)
        rejected = report.rejected_tests()
        print(
            f"{name:15s}: {report.verdict.upper()} ({len(rejected)} of "
            f"{len(report['tests'])} tests rejected"
            + (f", first: {rejected[0]['test']} at step {rejected[0]['step']}" if rejected else "")
            + ")"
        )
        verdicts[name] = report.accepted
    ok = verdicts["exact Qd"] and not verdicts["first-order Qd"]
    print("as expected" if ok else "UNEXPECTED verdicts")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
