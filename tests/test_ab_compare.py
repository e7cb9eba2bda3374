"""experiments/ab_compare.py: two exports of the same commit compile, time and agree."""
from __future__ import annotations

import pathlib
import re
import subprocess
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_ab_compare_times_two_exports_of_head_with_equal_outputs():
    result = subprocess.run(
        [sys.executable, "experiments/ab_compare.py", "--n", "24", "--rounds", "2", "HEAD", "HEAD"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    rows = re.findall(r"HEAD: median +([\d.]+) ms +min +([\d.]+) ms +baseline/this +([\d.]+)x"
                      r" +pairs (\d+) +prob_sum ([-\d.]+)", result.stdout)
    assert len(rows) == 2, result.stdout
    (median0, min0, ratio0, pairs0, sum0), (median1, min1, _, pairs1, sum1) = rows
    assert float(ratio0) == 1.0
    assert 0 < float(min0) <= float(median0) and 0 < float(min1) <= float(median1)
    # Same code, same inputs: the same selected pairs and probabilities.
    assert (pairs0, sum0) == (pairs1, sum1) and int(pairs0) > 0
