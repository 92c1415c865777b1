"""Ctrl-C: SIGINT to a child Python process in a long run raises KeyboardInterrupt there and
leaves the same valid interrupted log as the CLI."""

import os
import signal
import subprocess
import sys
import time

import pytest

import truthsim
from conftest import run_cli

CHILD = r"""
import sys, truthsim
s = truthsim.Scenario.load(sys.argv[1])
out = sys.argv[2] if len(sys.argv) > 2 else None
print("started", flush=True)
try:
    s.run(runs=4_000_000, out=out)
except KeyboardInterrupt:
    print("KeyboardInterrupt", flush=True)
    sys.exit(130)
print("finished", flush=True)
"""


def interrupt_child(repo, *args):
    scenario = str(repo / "benches" / "scenarios" / "w1_gauss_markov.toml")
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD, scenario, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "started"
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    start = time.monotonic()
    out, err = p.communicate(timeout=60)
    return p.returncode, out, err, time.monotonic() - start


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to a child process")
def test_sigint_leaves_an_interrupted_log(cli, repo, tmp_path):
    log = tmp_path / "w1.mcap"
    code, out, err, took = interrupt_child(repo, str(log))
    assert code == 130 and out.strip() == "KeyboardInterrupt", (code, out, err)
    assert "partial log (status `interrupted`) written to" in err
    assert took < 10, f"the run took {took:.1f} s to stop"
    read = truthsim.read_log(log)
    assert read.status == "interrupted" and read.interrupted
    assert read.verdict is None
    assert read.runs_completed < 4_000_000
    # The CLI reads it as its own interrupted log.
    p = run_cli(cli, "inspect", str(log))
    assert p.returncode == 0 and "interrupted" in p.stdout


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to a child process")
def test_sigint_without_a_log(repo):
    code, out, err, took = interrupt_child(repo)
    assert code == 130 and out.strip() == "KeyboardInterrupt", (code, out, err)
    assert took < 10
