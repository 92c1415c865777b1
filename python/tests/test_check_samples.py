"""truthsim.check_samples equals `truthsim check --samples` on the same data, every statistic
(`check --json`), for an array, a subset of steps and a pandas DataFrame."""

import numpy as np
import pytest

import truthsim
from conftest import cli_json


def double_integrator(runs: int, seed: int, first_order: bool = False) -> np.ndarray:
    """A NumPy simulator of scenarios/double_integrator.toml: (runs, K + 1, 2)."""
    s = truthsim.Scenario.load("double_integrator")
    a = s.analytic()
    phi = a.phi
    qd = np.diag(np.diag(a.qd)) * [0.0, 1.0] if first_order else a.qd
    p0 = a.cov[0]
    rng = np.random.default_rng(seed)

    def factor(m):
        w, v = np.linalg.eigh(m)
        return v * np.sqrt(np.clip(w, 0.0, None))

    x = np.empty((runs, s.steps + 1, 2))
    x[:, 0] = rng.standard_normal((runs, 2)) @ factor(p0).T
    l = factor(qd)
    for k in range(s.steps):
        x[:, k + 1] = x[:, k] @ phi.T + rng.standard_normal((runs, 2)) @ l.T
    return x


def write_csv(path, x, states):
    runs, e, n = x.shape
    run = np.repeat(np.arange(runs), e)
    step = np.tile(np.arange(e), runs)
    rows = np.column_stack([run, step, x.reshape(-1, n)])
    # %.17g: every double exactly, so the CLI reads the same bits.
    fmt = ["%d", "%d"] + ["%.17g"] * n
    np.savetxt(path, rows, fmt=fmt, delimiter=",", header="run,step," + ",".join(states), comments="")


@pytest.mark.parametrize("first_order", [False, True])
def test_check_samples_equals_cli(cli, tmp_path, first_order):
    x = double_integrator(500, seed=5, first_order=first_order)
    s = truthsim.Scenario.load("double_integrator")
    csv = tmp_path / "samples.csv"
    write_csv(csv, x, s.states)
    doc = cli_json(cli, "check", "--samples", str(csv), "--against", "double_integrator", "--json")

    report = truthsim.check_samples(x, s)
    assert report == doc["report"]
    assert report.check_json() == doc
    assert report.accepted == (not first_order) == (doc["verdict"] == "accepted")

    # The checkpoints alone, named by `steps`: the same report.
    steps = s.checkpoints
    assert truthsim.check_samples(x[:, steps, :], s, steps=steps) == doc["report"]
    # By name, and at another alpha (the CLI's --alpha).
    doc_alpha = cli_json(
        cli, "check", "--samples", str(csv), "--against", "double_integrator", "--json", "--alpha", "0.05"
    )
    assert truthsim.check_samples(x, "double_integrator", alpha=0.05) == doc_alpha["report"]


def test_check_samples_dataframe(cli, tmp_path):
    pd = pytest.importorskip("pandas")
    x = double_integrator(300, seed=9)
    s = truthsim.Scenario.load("double_integrator")
    csv = tmp_path / "samples.csv"
    write_csv(csv, x, s.states)
    doc = cli_json(cli, "check", "--samples", str(csv), "--against", "double_integrator", "--json")
    runs, e, n = x.shape
    df = pd.DataFrame(x.reshape(-1, n), columns=s.states)
    df["run"] = np.repeat(np.arange(runs), e)
    df["step"] = np.tile(np.arange(e), runs)
    # Any row order: runs are matched by index, states by name.
    df = df.sample(frac=1.0, random_state=1)[["step", s.states[1], "run", s.states[0]]]
    assert truthsim.check_samples(df, s) == doc["report"]
