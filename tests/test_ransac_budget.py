"""experiments/ransac_budget.py: its matching and solving are evaluate.py's (the oracle on the
reference's fox data, per query, at two budgets and seeds), and its seeds reach COLMAP."""
from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from a2gnn_jax import evaluation
from a2gnn_jax.inference.pose import LO_RANSAC
from conftest import REPO_ROOT, require_shared

_spec = importlib.util.spec_from_file_location("ransac_budget",
                                               REPO_ROOT / "experiments" / "ransac_budget.py")
ransac_budget = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ransac_budget)


@pytest.mark.parametrize("trials, seed", [(50, 0), (10000, 3)])
def test_the_scripts_poses_are_evaluate_pys(trials, seed):
    dataset = evaluation.load_released_dataset(require_shared("released_format/fox"))
    matched, unbuilt = ransac_budget.matched_queries(evaluation.OracleMatcher(), dataset, 1)
    ransac = dataclasses.replace(LO_RANSAC, iterations=trials, seed=seed)
    run = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset,
                                  evaluation.RunSettings(ransac=ransac), progress=False)
    assert len(matched) + len(unbuilt) == run["n_queries"] and not unbuilt
    expected = {q["name"]: q["reproj_err_px"] for q in run["per_query"]}
    for scene, query in matched:
        assert scene == query.item.scene
        record = evaluation.score_query(query, 0.0, ransac)
        want = expected[query.item.name]
        got = record["reproj_err_px"]
        assert (want is None and not np.isfinite(got)) or got == pytest.approx(want, abs=0)


def test_bad_arguments_are_refused(capsys):
    for bad in (["--trials", "0"], ["--seeds", "-1"], ["--retrieval-ranks", "0"]):
        with pytest.raises(SystemExit):
            ransac_budget.parse_args(["--checkpoint", "x", "--data", "y"] + bad)
        assert bad[0] in capsys.readouterr().err
