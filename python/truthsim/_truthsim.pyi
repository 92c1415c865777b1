"""Type stubs of the extension module truthsim._truthsim (re-exported by truthsim)."""

import os
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

from ._report import Report

__version__: str

_Path = Union[str, "os.PathLike[str]"]

class Error(Exception):
    """Any failure of truthsim that is not bad input: a numerical failure, an I/O error (the
    CLI's exit code 3)."""

class InputError(Error):
    """Bad input (the CLI's exit code 2). ``str(e)`` is the CLI's message (without its
    ``error:`` prefix)."""

    #: The dotted key path (``model.states[0].tau_s``), or the argument (``runs``, ``x``,
    #: ``steps[2]``); empty when the problem is the whole file.
    key: str
    #: The file the bad value lives in (empty for an argument).
    file: str
    #: What is wrong.
    reason: str

class Analytic:
    """The analytic side of a scenario over its E recorded epochs (``truthsim analytic --json``)."""

    #: The recorded steps k, (E,) int64.
    steps: npt.NDArray[np.int64]
    #: t_k = k · dt in seconds, (E,).
    times: npt.NDArray[np.float64]
    #: μ_k, (E, n).
    mean: npt.NDArray[np.float64]
    #: P_k, (E, n, n).
    cov: npt.NDArray[np.float64]
    #: Φ of the first step, (n, n).
    phi: npt.NDArray[np.float64]
    #: Qd of the first step, (n, n).
    qd: npt.NDArray[np.float64]
    states: List[str]
    #: How the model was discretized.
    discretization: str

class RunResult:
    """What :meth:`Scenario.run` produced."""

    #: The recorded steps k, (E,) int64 — the log's ``/ensemble/moments`` epochs.
    steps: npt.NDArray[np.int64]
    #: t_k in seconds, (E,).
    times: npt.NDArray[np.float64]
    #: Sample mean, (E, n).
    mean: npt.NDArray[np.float64]
    #: Unbiased sample covariance, (E, n, n).
    cov: npt.NDArray[np.float64]
    #: The acceptance report: a dict equal to ``check --json``'s ``"report"``.
    report: Report
    #: Whether the acceptance tests accepted the ensemble.
    accepted: bool
    #: Runs in the ensemble.
    runs: int
    #: The master seed.
    seed: int
    #: The log written (``out``), or None.
    log: Optional[str]
    #: The kept runs' states (keep_runs, K + 1, n) of a run without ``out``; None with a log
    #: (the kept runs are in it: ``read_log(r.log)["/runs/0/state"]``).
    kept: Optional[npt.NDArray[np.float64]]
    #: The design filters' verdicts (empty without ``[[filter]]``), as ``check --json``'s
    #: ``"filters"``: per filter a dict with ``name``, ``states``, ``verdict`` (consistent,
    #: optimistic or pessimistic), ``nees``, ``nis`` and ``max_sigma_ratio``.
    filters: List[Dict[str, Any]]

class Scenario:
    """A validated scenario: the model, its time grid, the ensemble and acceptance settings."""

    @staticmethod
    def load(name_or_path: _Path) -> "Scenario":
        """A built-in scenario by name (``Scenario.builtins()``), or a scenario file by path.

        Raises :class:`InputError` naming the file and key."""
    @staticmethod
    def from_toml(
        text: str, origin: str = "<string>", base_dir: Optional[_Path] = None
    ) -> "Scenario":
        """A scenario from its TOML text (``docs/scenario-format.md``). Files it references
        (CSV profiles) are read relative to ``base_dir`` (default: the working directory);
        ``origin`` names the text in error messages."""
    @staticmethod
    def builtins() -> Dict[str, str]:
        """The built-in scenarios: name → description."""
    @property
    def name(self) -> str: ...
    @property
    def description(self) -> str: ...
    @property
    def states(self) -> List[str]:
        """The state names, in order."""
    @property
    def units(self) -> List[str]:
        """The state units, in order."""
    @property
    def measurements(self) -> List[str]:
        """The measurement components (empty without a measurement model)."""
    @property
    def dt(self) -> float:
        """The step in seconds."""
    @property
    def steps(self) -> int:
        """The number of steps K: epochs 0 … K."""
    @property
    def duration(self) -> float:
        """K · dt in seconds."""
    @property
    def runs(self) -> int:
        """The scenario's number of runs."""
    @property
    def seed(self) -> int:
        """The scenario's master seed."""
    @property
    def record_every(self) -> int:
        """Moments are recorded every this many steps (checkpoints always)."""
    @property
    def alpha(self) -> float:
        """The family-wise α of the acceptance tests."""
    @property
    def checkpoints(self) -> List[int]:
        """The acceptance checkpoints: the steps ``check_samples`` needs."""
    @property
    def toml(self) -> str:
        """The scenario's TOML text."""
    def analytic(self, qd: str = "exact") -> Analytic:
        """The analytic mean and covariance at the recorded epochs, with Φ and Qd of the
        first step; ``qd`` is ``exact``, ``taylor`` or ``first-order`` (``analytic --qd``).
        Ctrl-C raises KeyboardInterrupt."""
    def run(
        self,
        runs: Optional[int] = None,
        seed: Optional[int] = None,
        threads: Optional[int] = None,
        out: Optional[_Path] = None,
        keep_runs: Optional[int] = None,
        alpha: Optional[float] = None,
    ) -> RunResult:
        """Simulates the ensemble and tests it: ``truthsim run`` (same seed, same bits).

        ``runs``, ``seed``, ``keep_runs``, ``alpha`` override the scenario's; ``threads``
        (default: every core) never changes a result. With ``out`` the run writes the CLI's
        log to that path (byte for byte the file ``truthsim run --out`` writes). The GIL is
        released while it runs. Ctrl-C (SIGINT, on the main thread) stops it within about
        50 ms and raises KeyboardInterrupt; with ``out`` the partial log is written first
        (status ``interrupted``; beside an existing file as ``<stem>.interrupted.mcap``).

        Raises :class:`InputError` naming the argument (``runs``, ``alpha``, ``threads``,
        ``keep_runs``) or the scenario key."""

def check_array(
    x: npt.NDArray[np.float64],
    scenario: Union[Scenario, _Path],
    steps: Sequence[int],
    alpha: Optional[float] = None,
) -> Report:
    """The core of :func:`truthsim.check_samples`: a C-contiguous float64 array."""

def read_log_raw(path: _Path) -> dict:
    """The core of :func:`truthsim.read_log`: plain values and arrays."""
