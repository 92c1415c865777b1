"""The Python package against the CLI, as docs/python.md reports it (medians of interleaved
repeats in one session).

    python python/benches/compare.py [--cli target/release/truthsim] [--example PATH] [--repeats 5]

1. W1 (benches/scenarios/w1_gauss_markov.toml, 10 000 runs × 10 000 steps): `truthsim run
   --quiet --out …` (the process's wall time) against `Scenario.load(…).run(out=…)` and
   `.run()` without a log (wall time of the call, in one interpreter).
2. check_samples on a (2000 runs × 101 epochs × 2) NumPy ensemble of double_integrator
   (K = 100 steps) against `truthsim check --samples FILE.csv --json` (the process) and against
   its library path without the CSV parsing (`cargo build --release --example
   check_samples_cost`, the same calls on the values in memory).
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import truthsim

REPO = Path(__file__).resolve().parents[2]


def wall(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def ensemble(runs: int, seed: int) -> np.ndarray:
    s = truthsim.Scenario.load("double_integrator")
    a = s.analytic()
    rng = np.random.default_rng(seed)
    w, v = np.linalg.eigh(a.qd)
    l = v * np.sqrt(np.clip(w, 0, None))
    w0, v0 = np.linalg.eigh(a.cov[0])
    l0 = v0 * np.sqrt(np.clip(w0, 0, None))
    x = np.empty((runs, s.steps + 1, 2))
    x[:, 0] = rng.standard_normal((runs, 2)) @ l0.T
    for k in range(s.steps):
        x[:, k + 1] = x[:, k] @ a.phi.T + rng.standard_normal((runs, 2)) @ l.T
    return x


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cli", default=str(REPO / "target" / "release" / "truthsim"))
    ap.add_argument(
        "--example", default=str(REPO / "target" / "release" / "examples" / "check_samples_cost")
    )
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    n = args.repeats
    tmp = Path(tempfile.mkdtemp())

    w1 = str(REPO / "benches" / "scenarios" / "w1_gauss_markov.toml")
    cli, py_log, py_mem = [], [], []
    for i in range(n):
        cli.append(wall(lambda: subprocess.run(
            [args.cli, "run", w1, "--quiet", "--out", str(tmp / "cli.mcap")], check=True)))
        py_log.append(wall(lambda: truthsim.Scenario.load(w1).run(out=tmp / "py.mcap")))
        py_mem.append(wall(lambda: truthsim.Scenario.load(w1).run()))
    c, pl, pm = (statistics.median(v) for v in (cli, py_log, py_mem))
    print(f"W1 run: CLI {c:.3f} s, Python run(out=…) {pl:.3f} s ({pl / c:.3f}×), "
          f"Python run() {pm:.3f} s ({pm / c:.3f}×)")
    print("  CLI", [f"{v:.3f}" for v in cli], "\n  out", [f"{v:.3f}" for v in py_log],
          "\n  mem", [f"{v:.3f}" for v in py_mem])

    x = ensemble(2000, seed=1)
    runs, e, dim = x.shape
    csv = tmp / "samples.csv"
    rows = np.column_stack([np.repeat(np.arange(runs), e), np.tile(np.arange(e), runs), x.reshape(-1, dim)])
    np.savetxt(csv, rows, fmt=["%d", "%d", "%.17g", "%.17g"], delimiter=",",
               header="run,step,p,v", comments="")
    s = truthsim.Scenario.load("double_integrator")
    assert s.states == ["p", "v"], s.states
    cli, py_name, py_obj, native = [], [], [], []
    for i in range(n):
        cli.append(wall(lambda: subprocess.run(
            [args.cli, "check", "--samples", str(csv), "--against", "double_integrator", "--json"],
            check=True, capture_output=True)))
        py_name.append(wall(lambda: truthsim.check_samples(x, "double_integrator")))
        py_obj.append(wall(lambda: truthsim.check_samples(x, s)))
        # Two in-process repeats, the second one timed (the first warms the allocator up, as
        # the Python calls before it did theirs).
        native.append(subprocess.run([args.example, str(csv), "double_integrator", "2"],
                                     check=True, capture_output=True, text=True).stdout.splitlines()[-1])
    with_parse = [float(l.split("path ")[1].split(" ms")[0]) for l in native]
    without = [float(l.split("parsing ")[1].split(" ms")[0]) for l in native]
    c, pn, po = (statistics.median(v) * 1e3 for v in (cli, py_name, py_obj))
    wp, wo = statistics.median(with_parse), statistics.median(without)
    print(f"check_samples (2000 × 101 × 2): CLI process {c:.1f} ms; library path with CSV "
          f"parsing {wp:.1f} ms, without {wo:.1f} ms; Python check_samples(x, name) {pn:.1f} ms "
          f"({pn / wo:.3f}× the path without parsing), with a loaded Scenario {po:.1f} ms "
          f"({po / wo:.3f}×)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
