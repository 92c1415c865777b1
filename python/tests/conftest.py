"""Shared fixtures: the truthsim CLI the package is compared with, and the repository root.

The CLI comes from ``TRUTHSIM_BIN`` (python/ci.sh sets it), else ``target/release/truthsim`` of
this repository: build it with ``cargo build --release --bin truthsim``.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def cli() -> str:
    given = os.environ.get("TRUTHSIM_BIN")
    path = Path(given) if given else REPO / "target" / "release" / "truthsim"
    if not path.is_file():
        message = (
            f"the truthsim CLI is not at {path}: build it with `cargo build --release --bin "
            "truthsim` in the repository root, or point TRUTHSIM_BIN at it"
        )
        if given:
            pytest.fail(message)
        pytest.skip(message)
    return str(path)


def run_cli(cli: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Runs the CLI; exit codes 0 and 1 (a rejected verdict) count as success when `check`."""
    p = subprocess.run([cli, *args], capture_output=True, text=True)
    if check and p.returncode not in (0, 1):
        raise AssertionError(f"truthsim {' '.join(args)} exited {p.returncode}: {p.stderr}")
    return p


def cli_json(cli: str, *args: str) -> dict:
    return json.loads(run_cli(cli, *args).stdout)
