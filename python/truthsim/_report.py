"""The acceptance report: a dict holding what ``truthsim check --json`` prints as ``"report"``."""

from __future__ import annotations

import json
from typing import Any, Dict


class Report(dict):
    """The verdict of the acceptance tests, as a ``dict``.

    Its items are exactly the ``"report"`` object of ``truthsim check --json``: ``alpha``,
    ``verdict``, ``structural``, ``tests`` (every test of the family with its statistic, dof,
    p-value, Holm-adjusted p-value and pass flag), ``skipped``, ``states``, ``units``,
    ``checkpoints`` and ``joint_steps``. ``accepted`` says whether the ensemble agrees with the
    analytic side at the family-wise ``alpha``; ``table()`` is the CLI's text table.
    """

    scenario: str
    runs: int
    _table: Any

    @classmethod
    def _from_json(cls, text: str, table: Any, scenario: str, runs: int) -> "Report":
        report = cls(json.loads(text))
        report._table = table
        report.scenario = scenario
        report.runs = runs
        return report

    @property
    def accepted(self) -> bool:
        """True when the verdict is ``accepted``."""
        return self["verdict"] == "accepted"

    @property
    def verdict(self) -> str:
        """``"accepted"`` or ``"rejected"``."""
        return self["verdict"]

    @property
    def alpha(self) -> float:
        """The family-wise α Holm ran at."""
        return self["alpha"]

    def rejected_tests(self) -> list:
        """The tests Holm rejects (each a dict)."""
        return [t for t in self["tests"] if not t["passed"]]

    def table(self) -> str:
        """The report as the CLI prints it."""
        return self._table.table()

    def check_json(self) -> Dict[str, Any]:
        """The whole document ``truthsim check --json`` prints for this report."""
        return {
            "format": "truthsim.check/1",
            "scenario": self.scenario,
            "runs": self.runs,
            "verdict": self["verdict"],
            "alpha": self["alpha"],
            "report": dict(self),
        }

    def __repr__(self) -> str:
        tests = len(self.get("tests", []))
        return (
            f"<truthsim.Report {self['verdict'].upper()} at alpha {self['alpha']}: "
            f"{len(self.rejected_tests())} of {tests} tests rejected>"
        )
