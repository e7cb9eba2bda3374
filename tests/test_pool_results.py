"""scripts/pool_results.py: per-scene AUCs, rows per retrieval rank or pooled over ranks,
against the closed-form AUC of one- and two-query curves."""
from __future__ import annotations

import importlib.util
import json

import pytest

from a2gnn_jax.inference.pose import LO_RANSAC, PROTOCOL_RANSAC
from conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location("pool_results",
                                               REPO_ROOT / "scripts" / "pool_results.py")
pool_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pool_results)


def _write_run(folder, rank, errors, ransac=None, rolls=None, prune_query=None):
    """An evaluate.py results.json with one run of `model` on scene "castle"."""
    folder.mkdir()
    per_query = [{"scene": "castle", "name": f"q{i}", "success": error is not None,
                  "reproj_err_px": error} for i, error in enumerate(errors)]
    run = {"checkpoint": "model", "topk": 1, "merge": "after", "retrieval_rank": rank,
           "per_query": per_query}
    if ransac is not None:
        run["ransac"] = ransac
    if rolls is not None:
        run["query_rolls_deg"] = rolls
    if prune_query is not None:
        run["prune_query"] = prune_query
    (folder / "results.json").write_text(json.dumps({"runs": [run]}))
    return str(folder)


def _rows(capsys):
    lines = capsys.readouterr().out.strip().splitlines()[2:]
    return {cells[1].strip(): [cell.strip() for cell in cells[2:-1]]
            for cells in (line.split("|") for line in lines)}


@pytest.mark.parametrize("pool", [False, True])
def test_ranks_get_rows_or_pool_into_one(tmp_path, capsys, pool):
    # One query at 1 px: the curve (0, 0) -> (1, 1), flat to 5 px: area 4.5 of 5 = 90 %;
    # with a failed query beside it: (0, 0) -> (1, 0.5), then 0.5: 2.25 of 5 = 45 %.
    first = _write_run(tmp_path / "rank1", 1, [1.0])
    second = _write_run(tmp_path / "rank2", 2, [None])
    assert pool_results.main([first, second] + (["--pool-ranks"] if pool else [])) == 0
    rows = _rows(capsys)
    if pool:
        assert list(rows) == ["model"]
        assert rows["model"][2].split("/")[1] == "45.0"
    else:
        assert sorted(rows) == ["model", "model (from rank 2)"]
        assert rows["model"][2].split("/")[1] == "90.0"
        assert rows["model (from rank 2)"][2].split("/")[1] == "0.0"


def test_runs_of_another_ransac_get_their_own_rows(tmp_path, capsys):
    protocol = _write_run(tmp_path / "protocol", 1, [None])
    explicit = _write_run(tmp_path / "explicit", 1, [None], PROTOCOL_RANSAC.options())
    lo = _write_run(tmp_path / "lo", 1, [1.0], LO_RANSAC.options())
    assert pool_results.main([protocol, explicit, lo]) == 0
    rows = _rows(capsys)
    assert sorted(rows) == ["model", "model (RANSAC colmap 10000)"]
    assert rows["model"][2].split("/")[1] == "0.0"
    assert rows["model (RANSAC colmap 10000)"][2].split("/")[1] == "90.0"


def test_runs_with_query_rolls_get_their_own_rows(tmp_path, capsys):
    plain = _write_run(tmp_path / "plain", 1, [None], rolls=[])
    rolled = _write_run(tmp_path / "rolled", 1, [1.0], LO_RANSAC.options(), rolls=[-12, 0, 12])
    assert pool_results.main([plain, rolled]) == 0
    rows = _rows(capsys)
    assert sorted(rows) == ["model", "model (RANSAC colmap 10000) (rolls -12/0/12)"]
    assert rows["model (RANSAC colmap 10000) (rolls -12/0/12)"][2].split("/")[1] == "90.0"


def test_runs_with_query_pruning_get_their_own_rows(tmp_path, capsys):
    plain = _write_run(tmp_path / "plain", 1, [None], rolls=[], prune_query=0)
    pruned = _write_run(tmp_path / "pruned", 1, [1.0], prune_query=256)
    both = _write_run(tmp_path / "both", 1, [1.0, None], rolls=[-12, 0, 12], prune_query=256)
    assert pool_results.main([plain, pruned, both]) == 0
    rows = _rows(capsys)
    assert sorted(rows) == ["model", "model (pruned to 256)",
                            "model (rolls -12/0/12, pruned to 256)"]
    assert rows["model (pruned to 256)"][2].split("/")[1] == "90.0"
    assert rows["model (rolls -12/0/12, pruned to 256)"][2].split("/")[1] == "45.0"


def test_a_folder_without_results_is_a_clear_error(tmp_path):
    (tmp_path / "run.log").write_text("not a folder")
    with pytest.raises(SystemExit, match="run.log: no results.json"):
        pool_results.main([str(tmp_path / "run.log")])
