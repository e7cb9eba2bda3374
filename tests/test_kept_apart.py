"""experiments/kept_apart.py: per-scene, mean, pooled and per-kind AUCs and the bootstrap
interval, against the closed-form AUC of curves of one to four queries."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location("kept_apart",
                                               REPO_ROOT / "experiments" / "kept_apart.py")
kept_apart = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kept_apart)


def _write(folder, scene, errors, recipe="reference", checkpoint="net", topk=1):
    """An evaluate.py results.json with one run of `checkpoint` on `scene` (None: failed)."""
    folder.mkdir()
    per_query = [{"scene": scene, "name": f"q{i}", "success": error is not None,
                  "reproj_err_px": error} for i, error in enumerate(errors)]
    run = {"checkpoint": checkpoint, "topk": topk, "merge": "after",
           "recipe": {"name": recipe}, "per_query": per_query}
    (folder / "results.json").write_text(json.dumps({"runs": [run]}))
    return str(folder)


def _tables(text):
    """The three tables of the output: row cells by '(row, topk)'."""
    tables, current = [], None
    for line in text.splitlines():
        if line.startswith("| row "):
            current = {}
            tables.append(current)
        elif line.startswith("|---") or not line.startswith("|"):
            continue
        else:
            cells = [cell.strip() for cell in line.strip("|").split("|")]
            current[(cells[0], int(cells[1]))] = cells[2:]
    return tables


def _floats(cell):
    return [float(value) for value in cell.split("/")]


def test_per_scene_mean_pooled_and_kind_against_closed_form(tmp_path, capsys):
    # Scene A, one query at 1 px: the curve (0, 0) -> (1, 1), flat: AUC@1 0 (an error equal
    # to the threshold does not count), @5 4.5/5 = 90 %, @10 9.5/10 = 95 %.
    # Scene B, three failures: 0. Mean over scenes 0 / 45 / 47.5. Pooled (1 px and three
    # failures): (0, 0) -> (1, 0.25), flat: @5 (0.125 + 4 * 0.25) / 5 = 22.5 %,
    # @10 (0.125 + 9 * 0.25) / 10 = 23.75 %.
    a = _write(tmp_path / "a", "A", [1.0])
    b = _write(tmp_path / "b", "B", [None, None, None])
    assert kept_apart.main([a, b, "--kind", "A=outside", "--kind", "B=outside",
                            "--resamples", "200"]) == 0
    per_scene, summary, per_kind = _tables(capsys.readouterr().out)
    row = ("reference: net", 1)
    assert _floats(per_scene[row][0]) == pytest.approx([0.0, 90.0, 95.0])
    assert _floats(per_scene[row][1]) == pytest.approx([0.0, 0.0, 0.0])
    scenes, queries, mean, pooled, _ = summary[row]
    assert (scenes, queries) == ("2", "4")
    assert _floats(mean) == pytest.approx([0.0, 45.0, 47.5])
    assert _floats(pooled) == pytest.approx([0.0, 22.5, 23.75], abs=0.051)
    # One kind holding both scenes: its figure is the pooled one.
    assert _floats(per_kind[row][0]) == pytest.approx([0.0, 22.5, 23.75], abs=0.051)
    # --scene-px 5: the per-scene and per-kind cells at 5 px only, the summary unchanged.
    assert kept_apart.main([a, b, "--kind", "A=outside", "--kind", "B=outside",
                            "--resamples", "20", "--scene-px", "5"]) == 0
    per_scene, summary, per_kind = _tables(capsys.readouterr().out)
    assert per_scene[row][:2] == ["90.0", "0.0"] and per_kind[row] == ["22.5"]
    assert _floats(summary[row][2]) == pytest.approx([0.0, 45.0, 47.5])


def test_bootstrap_interval_against_the_enumerated_distribution():
    # Two queries, 1 px and a failure. A draw of two gives both at 1 px: the curve
    # (0, 0) -> (1, 0.5) -> (1, 1) (the reference's curve keeps tied errors as steps),
    # flat: AUC@5 (0.25 + 4) / 5 = 85 %, p 1/4; one of each: (0, 0) -> (1, 0.5), flat:
    # (0.25 + 2) / 5 = 45 %, p 1/2; two failures: 0, p 1/4. The 2.5th and 97.5th
    # percentiles of many draws are 0 and 85.
    low, high = kept_apart.bootstrap_interval([1.0, np.inf], 5.0, 4000, seed=3)
    assert (low, high) == pytest.approx((0.0, 85.0))
    # A 40 % interval (30th to 70th percentile) holds 45 only: each end has p 1/4 < 30 %.
    assert kept_apart.bootstrap_interval([1.0, np.inf], 5.0, 4000, seed=3,
                                         confidence=0.4) == pytest.approx((45.0, 45.0))
    # Identical queries: every draw is the same, the interval a point; five at 1 px:
    # (0, 0) -> (1, 0.2), steps to 1, flat: (0.1 + 4) / 5 = 82 %.
    assert kept_apart.bootstrap_interval([1.0] * 5, 5.0, 50, seed=0) == pytest.approx((82.0, 82.0))


def test_rows_by_recipe_missing_scene_and_kinds(tmp_path, capsys):
    folders = [_write(tmp_path / "ref_a", "A", [1.0]),
               _write(tmp_path / "acc_a", "A", [None], recipe="accurate"),
               _write(tmp_path / "ref_b", "B", [3.0])]
    assert kept_apart.main(folders + ["--resamples", "10", "--label", "A2=net"]) == 0
    per_scene, summary, per_kind = _tables(capsys.readouterr().out)
    assert set(per_scene) == {("reference: A2", 1), ("accurate: A2", 1)}
    assert per_scene[("accurate: A2", 1)][1] == "-"       # no run on B
    assert summary[("accurate: A2", 1)][1:] == ["-"] * 4
    # A at 1 px: 90 % at 5 px; B at 3 px: (0, 0) -> (3, 1), flat: (1.5 + 2) / 5 = 70 %;
    # mean 80; pooled (0, 0) -> (1, 0.5) -> (3, 1), flat: (0.25 + 1.5 + 2) / 5 = 75 %.
    assert _floats(summary[("reference: A2", 1)][2])[1] == pytest.approx(80.0)
    assert _floats(summary[("reference: A2", 1)][3])[1] == pytest.approx(75.0)
    # Scenes without a kind are "other": one column.
    assert len(per_kind[("reference: A2", 1)]) == 1


def test_same_scene_twice_and_bad_flags_are_refused(tmp_path):
    first = _write(tmp_path / "one", "A", [1.0])
    second = _write(tmp_path / "two", "A", [2.0])
    with pytest.raises(SystemExit, match="scene A is also in"):
        kept_apart.main([first, second])
    with pytest.raises(SystemExit, match="no results.json"):
        kept_apart.main([str(tmp_path)])
    with pytest.raises(SystemExit):
        kept_apart.main([first, "--kind", "A"])
    with pytest.raises(SystemExit):
        kept_apart.main([first, "--resamples", "0"])


def test_pool_folds_gathers_a_scenes_queries_from_several_folders(tmp_path, capsys):
    # Two folds of scene A under differently named checkpoints shown as one row give the
    # figures of one folder holding all three queries (that path: the closed-form test).
    first = _write(tmp_path / "one", "A", [1.0, None], checkpoint="fold0/finetuned")
    second = _write(tmp_path / "two", "A", [2.0], checkpoint="fold1/finetuned")
    whole = _write(tmp_path / "whole", "A", [1.0, None, 2.0], checkpoint="tuned")
    kept_apart.main([first, second, "--pool-folds", "--label", "tuned=fold0/finetuned",
                     "--label", "tuned=fold1/finetuned", "--resamples", "10"])
    pooled = _tables(capsys.readouterr().out)
    kept_apart.main([whole, "--resamples", "10"])
    assert pooled == _tables(capsys.readouterr().out)
    assert pooled[0][("reference: tuned", 1)] != ["-"]
