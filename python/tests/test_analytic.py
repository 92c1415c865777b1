"""Scenario.analytic() equals `truthsim analytic --json` bit for bit."""

import numpy as np
import pytest

import truthsim
from conftest import cli_json


def same_bits(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("name", list(truthsim.Scenario.builtins()))
def test_analytic_equals_cli_json(cli, name):
    doc = cli_json(cli, "analytic", name, "--json")
    s = truthsim.Scenario.load(name)
    a = s.analytic()
    assert doc["states"] == s.states == a.states
    assert doc["dt"] == s.dt
    same_bits(a.times, doc["times"])
    same_bits(a.mean, doc["mean"])
    same_bits(a.cov, doc["covariance"])
    same_bits(a.phi, doc["phi"])
    same_bits(a.qd, doc["qd"])
    assert a.steps[0] == 0 and a.steps[-1] == s.steps
    np.testing.assert_array_equal(a.times, a.steps * s.dt)


@pytest.mark.parametrize("qd", ["taylor", "first-order"])
def test_other_discretizations_equal_cli(cli, qd):
    doc = cli_json(cli, "analytic", "double_integrator", "--json", "--qd", qd)
    a = truthsim.Scenario.load("double_integrator").analytic(qd=qd)
    same_bits(a.qd, doc["qd"])
    same_bits(a.cov, doc["covariance"])


def test_scenario_attributes(repo):
    s = truthsim.Scenario.load(repo / "scenarios" / "ex4_17_rw_bias.toml")
    assert s.name == "ex4_17_rw_bias"
    assert s.states == ["dp", "dv", "db_a"]
    assert s.units == ["m", "m/s", "m/s^2"]
    assert (s.dt, s.steps, s.runs, s.seed) == (1.0, 600, 2000, 417)
    assert s.checkpoints == [1, 2, 5, 10, 60, 200, 600]
    t = truthsim.Scenario.from_toml(s.toml)
    assert t.states == s.states and t.steps == s.steps
    assert "ex4_18_ins_1d" in truthsim.Scenario.builtins()
