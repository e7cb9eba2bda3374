"""`map finetune`, the training loop's budget (deadline, patience, the start validated),
the map's weights key and `localize`'s choice of weights.

The map: six fox photos downscaled to 320 px, built with `map build` (seconds); the
weights: a small random model (compiles in seconds). References: the map file's sha256
from hashlib, the metrics rows the loop writes, closed forms of the stop rules.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import time

import numpy as np
import pycolmap
import pytest

from a2gnn_jax import localize, outputs, training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.map import __main__ as map_cli
from a2gnn_jax.map import finetune, map_weights, mapfile
from conftest import require_shared
from helpers import downscaled_photos, tiny_experiment
from small_model import save_random_checkpoint

PHOTO_SIZE = 320
FIRST_PHOTO, NUM_PHOTOS = 9, 6


def read_rows(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ------------------------------------------------------------------ the loop's stop rules
def test_a_deadline_in_the_past_ends_the_run_after_one_validated_step(tmp_path):
    result = training.train(tiny_experiment(steps=50, eval_every=20), tmp_path,
                            progress=False, deadline=time.monotonic() - 1.0)
    assert (result.step, result.stopped, result.best_step) == (1, "deadline", 1)
    rows = read_rows(tmp_path / training.METRICS_FILE)
    assert [row["step"] for row in rows] == [1] and "val_loss" in rows[0]
    assert result.params_dir is not None and (result.params_dir / "model.yaml").is_file()


def test_validate_start_checkpoints_step_zero_and_patience_stops_a_run_that_does_not_improve(
        tmp_path):
    # Plain gradient steps of 1e-30 leave float32 weights as they are, so every validation
    # equals the start's: none improves, and patience 2 ends the run at step 2.
    config = tiny_experiment(steps=50, eval_every=1)
    config = type(config)(model=config.model, data=config.data,
                          train=type(config.train)(**{**config.train.__dict__,
                                                      "optimizer": "sgd", "lr": 1e-30}))
    result = training.train(config, tmp_path, progress=False, patience=2, validate_start=True)
    rows = read_rows(tmp_path / training.METRICS_FILE)
    validated = [row for row in rows if "val_loss" in row]
    assert [row["step"] for row in validated] == [0, 1, 2]
    assert len({row["val_loss"] for row in validated}) == 1
    assert (result.step, result.stopped) == (2, "patience")
    assert result.best_metric == validated[0]["val_loss"]   # the start's, never beaten
    assert [row["step"] for row in rows][:1] == [0]


def test_patience_must_be_positive(tmp_path):
    with pytest.raises(ValueError, match="patience"):
        training.train(tiny_experiment(steps=2, eval_every=1), tmp_path, progress=False,
                       patience=0)


# --------------------------------------------------------------------------- the map
@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> pathlib.Path:
    return downscaled_photos(require_shared("data/fox/images"), tmp_path_factory.mktemp("photos"),
                             FIRST_PHOTO, NUM_PHOTOS, PHOTO_SIZE)


@pytest.fixture(scope="module")
def built(photos, tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("built") / "map"
    assert map_cli.main(["build", "--images", str(photos), "--out", str(out),
                         "--max-keypoints", "512", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> pathlib.Path:
    return save_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "small")


@pytest.fixture(scope="module")
def finetuned(built, photos, checkpoint) -> dict:
    """One short fine-tune (the budget runs out during the first step)."""
    argv = ["finetune", str(built), "--images", str(photos), "--checkpoint",
            str(checkpoint), "--minutes", "0.01", "--no-progress"]
    code = map_cli.main(argv)
    return dict(code=code, argv=argv)


def test_finetune_prepares_the_photos_trains_and_validates_the_start(built, finetuned,
                                                                     photos):
    assert finetuned["code"] == 0
    work = built / finetune.WORK_DIR
    names = sorted(path.name for path in photos.iterdir())
    held_back = names[::5]                        # every 5th of the six photos by name
    train_model = pycolmap.Reconstruction(str(work / "data" / "train_model"))
    assert sorted(image.name for image in train_model.images.values()) == [
        name for name in names if name not in held_back]
    assert (work / "data" / "val_queries.txt").read_text().split() == held_back
    rows = read_rows(work / "run" / training.METRICS_FILE)
    validated = [row for row in rows if "val_auc_5px" in row]
    assert [row["step"] for row in validated] == [0, 1]
    # Validation: the two held-back photos, each against its three best map photos.
    assert validated[0]["val_n_queries"] == 2 * 3


def test_finetuned_weights_are_keyed_to_the_map_file(built, finetuned, tmp_path):
    assert finetuned["code"] == 0
    weights = built / map_weights.WEIGHTS_DIR
    if not weights.is_dir():
        # The start stayed best: nothing written, and localize needs --checkpoint.
        with pytest.raises(ValueError, match="--checkpoint is required"):
            map_weights.checkpoint_for_map(None, built)
        return
    extra = json.loads((weights / orbax_io.EXTRA_FILE).read_text())
    digest = hashlib.sha256((built / mapfile.FILE_NAME).read_bytes()).hexdigest()
    assert extra["map_sha256"] == digest
    chosen, lines = map_weights.checkpoint_for_map(None, built)
    assert chosen == weights and "fine-tuned" in lines[0]
    explicit = tmp_path / "other"
    assert map_weights.checkpoint_for_map(explicit, built)[0] == explicit


def test_weights_of_another_map_version_are_not_used(tmp_path, checkpoint):
    folder = tmp_path / "map"
    folder.mkdir()
    (folder / mapfile.FILE_NAME).write_bytes(b"map version 2")
    params, config, _ = orbax_io.restore_params(checkpoint)
    orbax_io.save_params(folder / map_weights.WEIGHTS_DIR, params, config,
                         extra={"map_sha256": hashlib.sha256(b"map version 1").hexdigest()})
    weights, note = map_weights.finetuned_weights(folder)
    assert weights is None and "another version" in note
    with pytest.raises(ValueError, match="another version.*--checkpoint is required"):
        map_weights.checkpoint_for_map(None, folder)
    (folder / mapfile.FILE_NAME).write_bytes(b"map version 1")
    assert map_weights.finetuned_weights(folder) == (folder / map_weights.WEIGHTS_DIR, "")


def test_map_build_overwrite_replaces_a_finetuned_map(built, finetuned, photos):
    # The fine-tune's folders are recorded in the map's marker: the map stays map build's.
    assert finetuned["code"] == 0
    assert not outputs.foreign_entries(built, map_cli.BUILD_TOOL, map_cli.MAP_LAYOUT)
    note = built / finetune.WORK_DIR / "a user's note.txt"
    note.write_text("inside a listed folder")
    assert not outputs.foreign_entries(built, map_cli.BUILD_TOOL, map_cli.MAP_LAYOUT)
    note.unlink()
    (built / "notes.txt").write_text("the user's")
    assert outputs.foreign_entries(built, map_cli.BUILD_TOOL, map_cli.MAP_LAYOUT) == ["notes.txt"]
    (built / "notes.txt").unlink()


def test_a_second_run_continues_the_first(built, finetuned, photos, checkpoint):
    assert finetuned["code"] == 0
    rows_before = read_rows(built / finetune.WORK_DIR / "run" / training.METRICS_FILE)
    assert map_cli.main(finetuned["argv"]) == 0
    rows = read_rows(built / finetune.WORK_DIR / "run" / training.METRICS_FILE)
    assert rows[:len(rows_before)] == rows_before
    steps = [row["step"] for row in rows if "val_loss" in row]
    # The run goes on from step 1 (no second start validation, no step run twice).
    assert steps[:2] == [0, 1] and len(steps) == 3 and steps[2] > 1


def test_a_run_with_other_settings_is_not_continued_silently(built, finetuned, capsys):
    assert finetuned["code"] == 0
    assert map_cli.main(finetuned["argv"] + ["--seed", "7"]) == 2
    assert "pass --restart to start over" in capsys.readouterr().err


def test_a_map_too_small_to_finetune_says_how_many_photos_it_needs(built, photos, checkpoint,
                                                                   tmp_path, capsys):
    small = tmp_path / "small"
    small.mkdir()
    map_file = mapfile.read(built / mapfile.FILE_NAME)
    keep = 3
    offsets = map_file.tie_offsets[:keep + 1]
    few = mapfile.MapFile(
        detection=map_file.detection, cameras=map_file.cameras,
        image_names=map_file.image_names[:keep], point_ids=map_file.point_ids,
        point_xyz=map_file.point_xyz, point_rgb=map_file.point_rgb,
        image_camera=map_file.image_camera[:keep], image_R=map_file.image_R[:keep],
        image_t=map_file.image_t[:keep], tie_offsets=offsets,
        tie_xy=map_file.tie_xy[:offsets[-1]], tie_point=map_file.tie_point[:offsets[-1]])
    mapfile.write(small / mapfile.FILE_NAME, few)
    code = map_cli.main(["finetune", str(small), "--images", str(photos), "--model",
                         str(built / "sparse" / "0"), "--checkpoint", str(checkpoint)])
    assert code == 2
    message = capsys.readouterr().err
    assert f"3 photos; fine-tuning needs at least {finetune.MIN_IMAGES}" in message


@pytest.mark.parametrize("argv, message", [
    (["--minutes", "0"], "--minutes"),
    (["--val-every", "1"], "--val-every 1"),
])
def test_bad_options_are_named(built, photos, checkpoint, argv, message, capsys):
    code = None
    try:
        code = map_cli.main(["finetune", str(built), "--images", str(photos), "--checkpoint",
                             str(checkpoint), *argv])
    except SystemExit as exit_:      # argparse's refusal
        code = exit_.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_localize_without_checkpoint_names_what_to_do(tmp_path, photos, capsys):
    folder = tmp_path / "map"
    folder.mkdir()
    (folder / mapfile.FILE_NAME).write_bytes(b"not read before the weights are chosen")
    query = sorted(photos.iterdir())[0]
    code = localize.main(["--map", str(folder), "--queries", str(query),
                          "--out", str(tmp_path / "poses.txt")])
    assert code == 2
    assert "--checkpoint is required" in capsys.readouterr().err


def test_localize_takes_the_maps_finetuned_weights_without_checkpoint(built, photos, checkpoint,
                                                                     tmp_path, capsys):
    # Weights keyed to this map file, as `map finetune` writes them (here the small model's).
    copy = tmp_path / "map"
    copy.mkdir()
    (copy / mapfile.FILE_NAME).write_bytes((built / mapfile.FILE_NAME).read_bytes())
    params, config, _ = orbax_io.restore_params(checkpoint)
    orbax_io.save_params(copy / map_weights.WEIGHTS_DIR, params, config,
                         extra={"map_sha256": hashlib.sha256(
                             (copy / mapfile.FILE_NAME).read_bytes()).hexdigest(),
                                "start_checkpoint": str(checkpoint)})
    query = sorted(photos.iterdir())[0]
    out = tmp_path / "poses.txt"
    argv = ["--map", str(copy), "--map-images", str(photos), "--queries", str(query),
            "--no-database-cache"]
    code = localize.main(argv + ["--out", str(out)])
    assert code in (0, 1)          # random weights need not localise it
    printed = capsys.readouterr().out
    assert f"weights: the map's fine-tuned ones, {copy / map_weights.WEIGHTS_DIR}" in printed
    # Their start is the fallback (the same weights here: never more inliers, so the
    # fine-tuned weights' result stands, and the status table names them).
    assert f"fallback weights: {checkpoint}, the fine-tuned weights' start" in printed
    with open(localize.status_path(out)) as stream:
        header, row = [line.rstrip("\n").split("\t") for line in stream]
    assert header == list(localize.STATUS_COLUMNS)
    assert row[header.index("weights")] == str(copy / map_weights.WEIGHTS_DIR)
    code = localize.main(argv + ["--out", str(tmp_path / "alone.txt"), "--no-fallback"])
    assert code in (0, 1) and "fallback weights" not in capsys.readouterr().out


@pytest.mark.parametrize("preset", sorted(finetune.PRESETS))
def test_every_preset_is_a_valid_run_config(preset, tmp_path):
    from small_model import SMALL_MODEL
    config = finetune.experiment_config(SMALL_MODEL, tmp_path, "start",
                                        finetune.FinetuneOptions(preset=preset))
    assert config.train.init_from == "start" and config.train.best_metric == "val_auc_5px"
    assert [source.root for source in config.data.val] == ["val"] * 3
    assert [source.retrieval_rank for source in config.data.val] == [1, 2, 3]
    assert {source.root for source in config.data.train} == {"train"}
    assert config.train.anchor_weight == (100.0 if preset == "anchored" else 0.0)
