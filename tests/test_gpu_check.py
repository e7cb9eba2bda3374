"""scripts/gpu_check.sh --cpu: the GPU check's commands run end to end at toy sizes and
print their figures (parity within tolerance, both precisions benched, training steps)."""
from __future__ import annotations

import json
import os
import subprocess

import pytest

from conftest import REPO_ROOT, require_shared


@pytest.mark.slow   # full parity on both fixtures + benches: minutes (the parity CLI's own
                    # light test is test_parity's default-run case)
def test_gpu_check_dry_run_on_cpu(tmp_path):
    shared = require_shared("")
    out = tmp_path / "out"
    env = dict(os.environ, A2GNN_SHARED=str(shared),
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"))
    result = subprocess.run(["bash", str(REPO_ROOT / "scripts" / "gpu_check.sh"), "--cpu",
                             "--out", str(out)], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=1800)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "gpu_check: done" in result.stdout
    for name in ("parity_a2gnn", "parity_gomatch"):
        report = json.loads((out / f"{name}.json").read_text())
        assert report["ok"] is True, name
    for name in ("bench", "bench_train"):
        results = json.loads((out / f"{name}.json").read_text())
        text = json.dumps(results)
        assert '"float32"' in text and '"bfloat16"' in text, name
    rows = [json.loads(line) for line in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 2 and "training: 2 steps" in result.stdout
