import os
from typing import Any, Dict, Iterator, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

from ._report import Report as Report
from ._truthsim import (
    Analytic as Analytic,
    Error as Error,
    InputError as InputError,
    RunResult as RunResult,
    Scenario as Scenario,
    __version__ as __version__,
)

def check_samples(
    x: Union[npt.ArrayLike, Any],
    scenario: Union[Scenario, str, "os.PathLike[str]"],
    steps: Optional[Sequence[int]] = None,
    alpha: Optional[float] = None,
) -> Report:
    """Tests another simulator's ensemble against ``scenario`` (``truthsim check --samples``
    without a file): ``x`` (runs, K + 1, n), or (runs, len(steps), n) with ``steps``, or a
    pandas DataFrame ``run,step,<states…>``. ``alpha`` defaults to the scenario's."""

class Log:
    path: str
    status: str
    interrupted: bool
    runs_completed: int
    steps_completed: Optional[int]
    config: Dict[str, Any]
    verdict: Optional[str]
    acceptance: Optional[Dict[str, Any]]
    topics: Dict[str, Any]
    attachments: Dict[str, bytes]
    metadata: Dict[str, Dict[str, str]]
    @property
    def accepted(self) -> Optional[bool]: ...
    @property
    def states(self) -> list: ...
    def __getitem__(self, topic: str) -> Any: ...
    def __contains__(self, topic: str) -> bool: ...
    def __iter__(self) -> Iterator[str]: ...

def read_log(path: Union[str, "os.PathLike[str]"]) -> Log:
    """A truthsim log: per topic NumPy arrays, the run config, the verdict."""
