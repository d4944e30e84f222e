"""CLI start-up: `fourdmesh --help` and `fourdmesh ports` <= 2x a bare `python -c "import numpy"`.

    python -m pytest -m bench -s tests/bench/test_bench_cli.py

Each command is a fresh interpreter (subprocess), run REPEATS times interleaved with the
reference so that machine load hits both alike; the medians are compared.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.bench

REPEATS = 15
GOAL = 2.0


def _wall(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, timeout=60)
    return time.perf_counter() - t


# Every verb module imported and registered, as `fourdmesh --help` did before verb_index().
FULL = [sys.executable, "-c", "from fourdmesh.cli import build_parser; build_parser().format_help()"]


@pytest.mark.parametrize("args", [("--help",), ("ports", "--all"), None], ids=["help", "ports", "full-parser"])
def test_bench_cli_start_up(args):
    ref_cmd = [sys.executable, "-c", "import numpy"]
    cmd = FULL if args is None else [sys.executable, "-m", "fourdmesh", *args]
    _wall(ref_cmd), _wall(cmd)  # warm the file cache
    ref, ours = [], []
    for _ in range(REPEATS):
        ref.append(_wall(ref_cmd))
        ours.append(_wall(cmd))
    r, o = statistics.median(ref), statistics.median(ours)
    what = "build_parser() (all verb modules, as before)" if args is None else f"fourdmesh {' '.join(args)}"
    print(f"\n[bench cli] {what}: median {o * 1000:.0f} ms over {REPEATS} runs | "
          f"python -c 'import numpy' {r * 1000:.0f} ms | ratio {o / r:.2f} (goal <= {GOAL:g})")
    if args is not None:  # the full parser is the before-figure, not a goal
        assert o / r <= GOAL
