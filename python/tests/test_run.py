"""Scenario.run() equals `truthsim run` bit for bit for the same seed: the moments, the log file
itself, and the report (`check --json` on the CLI's log)."""

import filecmp
import threading
import time

import numpy as np
import pytest

import truthsim
from conftest import cli_json, run_cli


@pytest.mark.parametrize(
    "name, runs, seed", [("gauss_markov", 300, 7), ("ex4_18_ins_1d", 100, 3), ("ex4_17_rw_bias", 500, 1)]
)
def test_run_equals_cli(cli, tmp_path, name, runs, seed):
    cli_log = tmp_path / "cli.mcap"
    run_cli(cli, "run", name, "--runs", str(runs), "--seed", str(seed), "--quiet", "--out", str(cli_log))
    logged = truthsim.read_log(cli_log)["/ensemble/moments"]

    s = truthsim.Scenario.load(name)
    for r in (s.run(runs=runs, seed=seed), s.run(runs=runs, seed=seed, out=tmp_path / "py.mcap")):
        assert r.runs == runs and r.seed == seed
        for field in ("mean", "cov", "t", "step"):
            got = {"t": r.times, "step": r.steps}.get(field, getattr(r, field, None))
            assert got.tobytes() == logged[field].tobytes(), field
        doc = cli_json(cli, "check", str(cli_log), "--json")
        assert r.report == doc["report"]
        assert r.report.check_json() == doc
        assert r.accepted == (doc["verdict"] == "accepted")
    # Same inputs, same bytes: the Python log is the CLI's log.
    assert filecmp.cmp(cli_log, tmp_path / "py.mcap", shallow=False)


def test_threads_never_change_a_result():
    s = truthsim.Scenario.load("gauss_markov")
    a, b = s.run(runs=256, threads=1), s.run(runs=256, threads=2)
    assert a.cov.tobytes() == b.cov.tobytes() and a.report == b.report


def test_kept_runs_and_log_contents(tmp_path):
    s = truthsim.Scenario.load("ex4_17_rw_bias")
    r = s.run(runs=64, keep_runs=2)
    assert r.kept.shape == (2, s.steps + 1, 3) and r.log is None
    r = s.run(runs=64, keep_runs=2, out=tmp_path / "k.mcap")
    log = truthsim.read_log(r.log)
    assert log.status == "complete" and log.verdict == r.report.verdict
    assert log.config["runs"] == 64 and log.config["keep_runs"] == 2
    assert log["/runs/1/state"]["x"].shape[1] == 3
    assert log.attachments["scenario.toml"].decode() == s.toml
    assert log["/acceptance/results"]["p_value"].shape == (len(r.report["tests"]),)


def test_gil_is_released_while_running():
    ticks = []
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks.append(1)
            time.sleep(0.001)

    t = threading.Thread(target=count)
    t.start()
    try:
        start = len(ticks)
        truthsim.Scenario.load("gauss_markov").run(runs=200000, threads=1)
        during = len(ticks) - start
    finally:
        stop.set()
        t.join()
    assert during > 10, f"the counting thread ran {during} times during the run"


def test_design_filters_are_judged_as_by_the_cli(cli, tmp_path):
    # In memory and with a log: the filters' error tests are in the report's family and their
    # verdicts are `check --json`'s "filters", for the same seed.
    cli_log = tmp_path / "cli.mcap"
    run_cli(cli, "run", "ex4_18_filters", "--runs", "200", "--quiet", "--out", str(cli_log))
    doc = cli_json(cli, "check", str(cli_log), "--json")
    s = truthsim.Scenario.load("ex4_18_filters")
    for r in (s.run(runs=200), s.run(runs=200, out=tmp_path / "py.mcap")):
        assert r.report == doc["report"]
        assert r.filters == doc["filters"]
        assert [f["verdict"] for f in r.filters] == ["consistent", "optimistic"]
    assert truthsim.Scenario.load("gauss_markov").run(runs=64).filters == []
