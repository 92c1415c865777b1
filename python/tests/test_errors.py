"""Bad input raises truthsim.InputError with the CLI's message and the key path."""

import numpy as np
import pytest

import truthsim
from conftest import run_cli


def test_error_classes():
    assert issubclass(truthsim.InputError, truthsim.Error)
    assert issubclass(truthsim.Error, Exception)


def test_scenario_error_has_the_cli_message_and_key(cli, repo, tmp_path):
    text = (repo / "scenarios" / "gauss_markov.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("runs = 2000", "runs = -3"))
    with pytest.raises(truthsim.InputError) as e:
        truthsim.Scenario.load(bad)
    p = run_cli(cli, "analytic", str(bad), check=False)
    assert p.returncode == 2
    assert p.stderr.strip() == f"error: {e.value}"
    assert e.value.key == "ensemble.runs"
    assert e.value.file == str(bad)
    assert e.value.reason and e.value.reason in str(e.value)


def test_unknown_scenario(cli):
    with pytest.raises(truthsim.InputError) as e:
        truthsim.Scenario.load("no_such_scenario")
    p = run_cli(cli, "analytic", "no_such_scenario", check=False)
    assert p.returncode == 2 and p.stderr.strip() == f"error: {e.value}"


def test_from_toml_names_the_key():
    with pytest.raises(truthsim.InputError) as e:
        truthsim.Scenario.from_toml('name = "x"\n[time]\ndt_s = -1.0\n', origin="mine.toml")
    assert str(e.value).startswith("mine.toml: ")
    assert e.value.file == "mine.toml"


@pytest.mark.parametrize(
    "kwargs, key",
    [({"runs": 1}, "runs"), ({"alpha": 1.5}, "alpha"), ({"threads": 0}, "threads"), ({"runs": 100_000, "keep_runs": 70_000, "out": "x.mcap"}, "keep_runs")],
)
def test_run_arguments(kwargs, key, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(truthsim.InputError) as e:
        truthsim.Scenario.load("gauss_markov").run(**kwargs)
    assert e.value.key == key
    assert str(e.value).startswith(f"{key}: ")


def test_check_samples_input_errors():
    s = truthsim.Scenario.load("double_integrator")
    x = np.zeros((10, s.steps + 1, 2))
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(x[:, :5], s)
    assert e.value.key == "x"
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(x[:, :3], s, steps=[0, 1, 2])
    assert e.value.key == "steps"
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(x[:, :2], s, steps=[0, 10**6])
    assert e.value.key in ("steps[1]",)
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(np.zeros((10, s.steps + 1, 3)), s)
    assert e.value.key == "x"
    y = x.copy()
    y[3, 4, 1] = np.nan
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(y, s)
    assert e.value.key == "x[3, 4, 1]"
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(x[:1], s)
    with pytest.raises(truthsim.InputError) as e:
        truthsim.check_samples(x, s, alpha=0.0)
    assert e.value.key == "alpha"


def test_read_log_refuses_other_files(tmp_path):
    f = tmp_path / "not.mcap"
    f.write_bytes(b"hello")
    with pytest.raises(truthsim.InputError) as e:
        truthsim.read_log(f)
    assert str(f) in str(e.value)
