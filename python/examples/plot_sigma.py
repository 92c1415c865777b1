"""σ(t) from a truthsim log: the ensemble's sample σ against the analytic σ, per state.

    python python/examples/plot_sigma.py [SCENARIO] [OUT.png]

Runs SCENARIO (default: the built-in ex4_17_rw_bias, 500 runs) with a log, reads the log back
with truthsim.read_log and plots it with matplotlib — an optional dependency: without it the
example says so and exits 0.
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import truthsim


def main() -> int:
    scenario = sys.argv[1] if len(sys.argv) > 1 else "ex4_17_rw_bias"
    png = Path(sys.argv[2]) if len(sys.argv) > 2 else Path("sigma.png")
    with tempfile.TemporaryDirectory() as tmp:
        result = truthsim.Scenario.load(scenario).run(runs=500, out=Path(tmp) / "run.mcap")
        log = truthsim.read_log(result.log)
    analytic, ensemble = log["/analytic/moments"], log["/ensemble/moments"]
    print(f"{log}\nverdict: {log.verdict}")
    for i, (name, unit) in enumerate(zip(log.config["states"], log.config["units"])):
        ratio = ensemble["std"][-1, i] / analytic["std"][-1, i]
        print(f"  {name:6s} σ at t = {ensemble['t'][-1]:g} s: sample/analytic = {ratio:.4f}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install matplotlib): skipping the plot")
        return 0
    states = log.config["states"]
    fig, axes = plt.subplots(len(states), 1, sharex=True, figsize=(7, 2.2 * len(states)))
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(analytic["t"], analytic["std"][:, i], "k-", label="analytic σ")
        ax.plot(ensemble["t"], ensemble["std"][:, i], "C0--", label="sample σ")
        ax.set_ylabel(f"{states[i]} [{log.config['units'][i]}]")
        ax.legend(loc="upper left", fontsize="small")
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    fig.suptitle(f"{log.config['scenario']}: {log.verdict}")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    print(f"plot: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
