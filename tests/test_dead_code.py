"""No dead public code: every function, method, property and class of the packages is used somewhere in the tree
(the packages themselves, the tests or the benchmarks). vulture reads the source; nothing is imported or run.

Callbacks that a framework calls by name (asyncio's protocol methods) are the only names let through.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("vulture")

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("control", "links", "mission", "sim", "sitl")
#: Called by asyncio (protocols of loop.create_datagram_endpoint / create_connection), never by our code.
FRAMEWORK_CALLBACKS = {"connection_made", "connection_lost", "datagram_received", "error_received",
                       "data_received", "eof_received"}
KINDS = ("unused function", "unused method", "unused property", "unused class")


def test_no_unused_public_function() -> None:
    out = subprocess.run([sys.executable, "-m", "vulture", *PACKAGES, "tests", "bench", "--min-confidence", "60"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode in (0, 3), out.stderr  # 3: vulture found something (checked below)
    dead = []
    for line in out.stdout.splitlines():
        if not line.startswith(PACKAGES) or not any(k in line for k in KINDS):
            continue
        name = line.split("'")[1] if "'" in line else ""
        if name not in FRAMEWORK_CALLBACKS:
            dead.append(line)
    assert not dead, "unused code (delete it, or use it):\n" + "\n".join(dead)
