"""truthsim from Python: exact discretization, analytic covariance, seeded Monte Carlo
ensembles and calibrated acceptance tests for linear Gauss–Markov truth models.

The three calls most users need::

    import truthsim
    s = truthsim.Scenario.load("ex4_18_ins_1d")          # a built-in, or a .toml path
    r = s.run(runs=1000, seed=1, out="run.mcap")          # simulate + test (+ log)
    report = truthsim.check_samples(x, s)                 # test your own simulator's runs

``x`` is a NumPy array (runs, K + 1, n) of your runs, or (runs, len(steps), n) with ``steps``.
See ``docs/python.md`` for the whole API. The core is the Rust crate truthsim itself.
"""

from __future__ import annotations

import os
from typing import Any, Dict, Iterable, Optional, Sequence, Union

import numpy as np

from ._report import Report
from ._truthsim import (
    Analytic,
    Error,
    InputError,
    RunResult,
    Scenario,
    __version__,
    check_array as _check_array,
    read_log_raw as _read_log_raw,
)

__all__ = [
    "Analytic",
    "Error",
    "InputError",
    "Log",
    "Report",
    "RunResult",
    "Scenario",
    "check_samples",
    "read_log",
    "__version__",
]


def _input_error(key: str, reason: str) -> InputError:
    e = InputError(f"{key}: {reason}" if key else reason)
    e.key, e.file, e.reason = key, "", reason
    return e


def _scenario(scenario: Union[Scenario, str, "os.PathLike[str]"]) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    return Scenario.load(scenario)


def _from_dataframe(df: Any, s: Scenario):
    """The CSV layout ``run,step,<state names…>`` (optional ``t`` and measurement columns) as
    an array (runs, checkpoints, n) at the scenario's checkpoints, runs in ascending index."""
    cols = [str(c) for c in df.columns]
    for required in ("run", "step"):
        if required not in cols:
            raise _input_error("columns", f"the DataFrame has no `{required}` column")
    states = list(s.states)
    for name in states:
        if name not in cols:
            raise _input_error(
                "columns", f"the DataFrame has no column for state `{name}` (columns: {cols})"
            )
    known = {"run", "step", "t", *states, *s.measurements}
    for c in cols:
        if c not in known:
            raise _input_error(
                "columns",
                f"unknown column `{c}`: expected run, step, an optional t, the states "
                f"{states} and the measurements {list(s.measurements)}",
            )
    run = np.asarray(df["run"]).astype(np.int64)
    step = np.asarray(df["step"]).astype(np.int64)
    if (step < 0).any() or (step > s.steps).any():
        bad = int(step[(step < 0) | (step > s.steps)][0])
        raise _input_error(
            "step", f"step {bad} is beyond the scenario's last step {s.steps}"
        )
    checkpoints = np.asarray(s.checkpoints, dtype=np.int64)
    keep = np.isin(step, checkpoints)
    run, step = run[keep], step[keep]
    values = np.ascontiguousarray(df[states].to_numpy(dtype=np.float64)[keep])
    runs, r_index = np.unique(run, return_inverse=True)
    c_index = np.searchsorted(checkpoints, step)
    x = np.full((len(runs), len(checkpoints), len(states)), np.nan)
    filled = np.zeros((len(runs), len(checkpoints)), dtype=bool)
    # Later rows win, as in the CSV reader.
    x[r_index, c_index] = values
    filled[r_index, c_index] = True
    if len(runs) >= 2 and not filled.all():
        r, c = np.argwhere(~filled)[0]
        raise _input_error(
            "", f"run {int(runs[r])} has no state at checkpoint step {int(checkpoints[c])}"
        )
    return x, [int(k) for k in checkpoints]


def check_samples(
    x: Any,
    scenario: Union[Scenario, str],
    steps: Optional[Sequence[int]] = None,
    alpha: Optional[float] = None,
) -> Report:
    """Tests another simulator's ensemble against ``scenario``: ``truthsim check --samples``
    without a file.

    ``x`` is a NumPy array of shape (runs, K + 1, n) holding steps 0 … K of every run, or
    (runs, len(steps), n) with ``steps`` naming the step of each slice (every acceptance
    checkpoint, ``scenario.checkpoints``, must be among them), the states in the scenario's
    order and units; or a pandas DataFrame in the CSV layout ``run,step,<state names…>``.
    ``alpha`` defaults to the scenario's family-wise α. Returns the :class:`Report` (a dict
    equal to ``check --json``'s ``"report"``) with ``.accepted``.

    Raises :class:`InputError` naming the argument (``x``, ``steps[3]``, ``x[r, j, i]``) for data
    that does not fit.
    """
    s = _scenario(scenario)
    if hasattr(x, "columns") and hasattr(x, "to_numpy"):
        if steps is not None:
            raise _input_error("steps", "a DataFrame names its steps in its `step` column")
        x, steps = _from_dataframe(x, s)
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 3:
        raise _input_error(
            "x", f"must have 3 dimensions (runs, steps, states), got shape {arr.shape}"
        )
    if steps is None:
        if arr.shape[1] != s.steps + 1:
            raise _input_error(
                "x",
                f"has {arr.shape[1]} steps along its second axis; without `steps` it must "
                f"hold steps 0 … {s.steps} ({s.steps + 1})",
            )
        steps = range(s.steps + 1)
    return _check_array(arr, s, [int(k) for k in steps], alpha)


class Log:
    """A truthsim MCAP log read back (:func:`read_log`).

    ``topics`` maps each topic to its fields as NumPy arrays, every one with ``t`` and
    ``step``: the moment topics (``/analytic/moments``, ``/ensemble/moments``,
    ``/measurements/moments``, ``/checkpoints/moments``) have ``runs`` (E,), ``mean`` (E, n),
    ``std`` (E, n) and ``cov`` (E, n, n); ``/runs/<i>/state`` has ``x`` (E, n) (and ``y_step``,
    ``y`` with a measurement model); ``/checkpoints/samples`` has ``x`` (C, runs, n);
    ``/checkpoints/joint`` is a list of the joint sets (``steps``, ``mean``, ``cov``);
    ``/acceptance/results`` has ``test``, ``state``, ``statistic``, ``dof``, ``p_value``,
    ``p_adjusted``, ``passed``. ``log["/ensemble/moments"]`` is ``log.topics[...]``.
    """

    def __init__(self, raw: Dict[str, Any]):
        self.path: str = raw["path"]
        #: ``complete``, ``interrupted`` or ``partial``.
        self.status: str = raw["status"]
        self.interrupted: bool = raw["interrupted"]
        self.runs_completed: int = raw["runs_completed"]
        self.steps_completed: Optional[int] = raw["steps_completed"]
        #: The effective run configuration (``truthsim.run_config``), typed.
        self.config: Dict[str, Any] = raw["config"]
        #: ``accepted``, ``rejected``, or None when the tests did not run (interrupted).
        self.verdict: Optional[str] = raw["verdict"]
        #: The ``truthsim.acceptance`` record (verdict, alpha, tests, rejected), or None.
        self.acceptance: Optional[Dict[str, Any]] = raw["acceptance"]
        self.topics: Dict[str, Any] = raw["topics"]
        #: ``scenario.toml`` and the files it references, as bytes.
        self.attachments: Dict[str, bytes] = raw["attachments"]
        #: Every metadata record as the file holds it (string values).
        self.metadata: Dict[str, Dict[str, str]] = raw["metadata"]

    @property
    def accepted(self) -> Optional[bool]:
        """True / False by the verdict; None without one."""
        return None if self.verdict is None else self.verdict == "accepted"

    @property
    def states(self) -> list:
        return list(self.config["states"])

    def __getitem__(self, topic: str) -> Any:
        return self.topics[topic]

    def __contains__(self, topic: str) -> bool:
        return topic in self.topics

    def __iter__(self) -> Iterable[str]:
        return iter(self.topics)

    def __repr__(self) -> str:
        return (
            f"<truthsim.Log {self.path!r}: {self.config['scenario']}, {self.status}, "
            f"{self.runs_completed} runs, verdict {self.verdict}>"
        )


def read_log(path: Union[str, "os.PathLike[str]"]) -> Log:
    """Reads a truthsim log (``truthsim run``'s or ``Scenario.run(out=…)``'s MCAP file): per
    topic, NumPy arrays of ``t`` and every numeric field; the run config; the verdict. A file
    that is not a finished or interrupted truthsim log raises :class:`InputError`."""
    return Log(_read_log_raw(path))

