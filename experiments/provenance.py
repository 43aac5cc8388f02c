"""Where an experiment's JSON came from: library commit, modified tracked files, date, machine.

Imported by the scripts of this folder (``python experiments/NAME.py`` puts the folder on the
path); the machine is :func:`jaxdmpc.benchmarks.solver.machine`, as the benchmarks record it.
"""

from __future__ import annotations

import datetime
import os
import subprocess

from jaxdmpc.benchmarks.solver import machine


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], capture_output=True, text=True, check=True,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        )  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.rstrip("\n")  # not strip(): a status line starts with a space


def provenance() -> dict:
    """``commit`` (short HEAD, None outside a git checkout), ``tree_modified`` (tracked files
    changed against it), ``date`` (UTC, ISO 8601) and ``machine``."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": _git("rev-parse", "--short", "HEAD"),
        "tree_modified": None if status is None else status.splitlines(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
    }
