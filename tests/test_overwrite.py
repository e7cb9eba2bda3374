"""No tool deletes or writes over what it did not make (`a2gnn_jax.outputs`).

Each case builds real folders in tmp_path (photos, the user's own files), runs the tool's
command line with and without --overwrite, and compares every file byte for byte with a
snapshot taken before (the reference: the bytes on disk, not the code under test). The
few runs that succeed use six fox photos at 320 px (SfM in seconds), eight linked fox
images for `prepare`, and the shared parity checkpoint for `convert`.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap

import cv2
import pycolmap
import pytest

from a2gnn_jax import convert, localize, outputs, plot, prepare
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.data import gomatch_format
from a2gnn_jax.evaluation import report
from a2gnn_jax.map import __main__ as map_cli
from a2gnn_jax.map import build, mapfile
from conftest import REPO_ROOT, require_shared

PHOTO_SIZE = 320
FOX_PHOTOS = ["0014.jpg", "0016.jpg", "0017.jpg", "0018.jpg", "0019.jpg", "0021.jpg"]
PREPARE_IMAGES = ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg", "0044.jpg", "0045.jpg",
                  "0046.jpg", "0049.jpg"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def snapshot(root: pathlib.Path) -> dict[str, bytes | str]:
    """Every entry under `root`: relative path -> file bytes, "<dir>" or "-> link"."""
    found = {}
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root).as_posix()
        if path.is_symlink():
            found[relative] = f"-> {os.readlink(path)}"
        elif path.is_dir():
            found[relative] = "<dir>"
        else:
            found[relative] = path.read_bytes()
    return found


def assert_kept(before: dict, root: pathlib.Path) -> None:
    """Every entry of `before` is still under `root`, byte for byte."""
    after = snapshot(root)
    changed = [name for name, content in before.items() if after.get(name) != content]
    assert not changed, changed


def downscale(source: pathlib.Path, target: pathlib.Path) -> None:
    image = cv2.imread(str(source), cv2.IMREAD_COLOR)
    scale = PHOTO_SIZE / max(image.shape[:2])
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    assert cv2.imwrite(str(target), cv2.resize(image, size, interpolation=cv2.INTER_AREA))


@pytest.fixture(scope="module")
def small_photos(tmp_path_factory) -> pathlib.Path:
    fox = require_shared("data/fox/images")
    folder = tmp_path_factory.mktemp("small") / "images"
    folder.mkdir()
    for name in FOX_PHOTOS:
        downscale(fox / name, folder / name)
    return folder


@pytest.fixture
def project(small_photos, tmp_path) -> pathlib.Path:
    """A COLMAP-style project P: P/images (the photos), P/notes.txt and P/sparse/0/x.bin
    of the user's."""
    root = tmp_path / "P"
    (root / "images").mkdir(parents=True)
    for name in FOX_PHOTOS:
        (root / "images" / name).write_bytes((small_photos / name).read_bytes())
    (root / "notes.txt").write_text("the user's notes")
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "x.bin").write_bytes(b"\x00user model\x01")
    return root


def run_map(argv, capsys) -> tuple[int, str, str]:
    code = map_cli.main(list(map(str, argv)) + ["--no-progress"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    return lines[0]


# ------------------------------------------------------------------------------ map build
@pytest.mark.parametrize("overwrite", [False, True])
@pytest.mark.parametrize("out", ["P", "P/images", "P/images/map"])
def test_map_build_never_touches_the_photos_or_the_project(project, tmp_path, capsys, out,
                                                           overwrite):
    """`--images P/images --out P` (and --out equal to or inside the photo folder) is
    refused, with or without --overwrite, and every file stays as it was."""
    before = snapshot(tmp_path)
    out_path = tmp_path / out
    code, _, err = run_map(["build", "--images", project / "images", "--out", out_path]
                           + (["--overwrite"] if overwrite else []), capsys)
    assert code == 2
    line = one_error_line(err)
    assert f"--out {out_path}" in line and f"--images {project / 'images'}" in line
    assert "pass --overwrite" not in line          # it would be refused all the same
    assert snapshot(tmp_path) == before             # nothing written, nothing removed


@pytest.mark.parametrize("overwrite", [False, True])
def test_map_build_refuses_a_folder_of_the_users_files(small_photos, tmp_path, capsys,
                                                       overwrite):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("\\section{mine}")
    (out / "map.npz").write_bytes(b"not a map, but named like one")
    before = snapshot(tmp_path)
    code, _, err = run_map(["build", "--images", small_photos, "--out", out]
                           + (["--overwrite"] if overwrite else []), capsys)
    assert code == 2
    line = one_error_line(err)
    assert str(out) in line and "thesis.tex" in line and "pass --overwrite" not in line
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("overwrite", [False, True])
def test_map_build_refuses_a_work_folder_it_did_not_make(small_photos, tmp_path, capsys,
                                                         overwrite):
    work = tmp_path / "somefolder"
    (work / "sub").mkdir(parents=True)
    (work / "sub" / "data.csv").write_text("1,2,3\n")
    (work / "database.db").write_bytes(b"the user's own database")
    before = snapshot(tmp_path)
    code, _, err = run_map(["build", "--images", small_photos, "--out", tmp_path / "map",
                            "--work", work] + (["--overwrite"] if overwrite else []), capsys)
    assert code == 2
    line = one_error_line(err)
    assert f"--work {work}" in line and "sub" in line and "pass --overwrite" not in line
    assert snapshot(tmp_path) == before


def test_map_build_then_overwrite_replaces_only_its_own_map(small_photos, tmp_path, capsys):
    """A real build (a truncated JPEG among the photos, an empty --work of the user's),
    its replacement with --overwrite, then a map folder the user added a file to."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in FOX_PHOTOS:
        (photos / name).write_bytes((small_photos / name).read_bytes())
    data = (small_photos / FOX_PHOTOS[0]).read_bytes()
    (photos / "cut.jpg").write_bytes(data[:len(data) // 2])      # OpenCV decodes half of it
    work = tmp_path / "scratch"
    work.mkdir()
    (tmp_path / "beside.txt").write_text("next to the map")
    out = tmp_path / "map"
    argv = ["build", "--images", photos, "--out", out, "--work", work,
            "--max-keypoints", 256]

    code, stdout, err = run_map(argv, capsys)
    assert code == 0, err
    assert "warning: skipped cut.jpg: truncated or corrupt image file" in stdout
    assert "6 photos to reconstruct" in stdout and "1 unreadable file(s) skipped" in stdout
    model = pycolmap.Reconstruction(str(out / "sparse/0"))
    registered = sorted(model.images[i].name for i in model.reg_image_ids())
    assert mapfile.read(out).image_names == registered and len(registered) >= build.MIN_IMAGES
    assert "cut.jpg" not in registered
    assert work.is_dir() and list(work.iterdir()) == []       # the user's folder stays, emptied
    marker = json.loads((out / outputs.MARKER).read_text())
    assert marker["tool"] == "map build"
    assert {"map.npz", "top_view.png", "sparse/0/points3D.bin"} <= set(marker["entries"])
    user_files = snapshot(tmp_path / "photos") | {"beside": (tmp_path / "beside.txt").read_bytes()}

    code, _, err = run_map(argv, capsys)                       # without --overwrite
    line = one_error_line(err)
    assert code == 2 and f"--out {out}" in line and "pass --overwrite" in line
    first = (out / mapfile.FILE_NAME).stat().st_ino
    code, _, err = run_map(argv + ["--overwrite"], capsys)
    assert code == 0, err
    assert (out / mapfile.FILE_NAME).stat().st_ino != first    # a new map in place
    assert snapshot(tmp_path / "photos") | {"beside": (tmp_path / "beside.txt").read_bytes()} \
        == user_files
    assert sorted(path.name for path in tmp_path.iterdir()) == [
        "beside.txt", "map", "photos", "scratch"]               # no staging left behind

    (out / "sparse" / "0" / "my_note.txt").write_text("mine")
    before = snapshot(tmp_path)
    code, _, err = run_map(argv + ["--overwrite"], capsys)
    line = one_error_line(err)
    assert code == 2 and "sparse/0/my_note.txt" in line and "pass --overwrite" not in line
    assert snapshot(tmp_path) == before


def test_map_folder_from_before_the_marker_is_recognised_by_its_layout(tmp_path):
    """Exactly the map's files: replaceable with --overwrite; one more file: not."""
    old = tmp_path / "map"
    (old / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (old / "sparse" / "0" / name).write_bytes(b"\x00")
    for name in (mapfile.FILE_NAME, map_cli.TOP_VIEW, map_cli.HELD_OUT):
        (old / name).write_bytes(b"\x00")
    folder = outputs.OutputFolder(old, "map build", flag="--out", overwrite=True,
                                  layout=map_cli.MAP_LAYOUT)
    assert folder.check() == []
    with pytest.raises(outputs.OutputRefused, match="pass --overwrite"):
        outputs.OutputFolder(old, "map build", flag="--out",
                             layout=map_cli.MAP_LAYOUT).check()
    (old / "photo.jpg").write_bytes(b"\xff\xd8\xff")
    with pytest.raises(outputs.OutputRefused, match="holds photo.jpg, which map build did not"):
        folder.check()
    # Only top_view.png (the required map file missing): not a map folder.
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / map_cli.TOP_VIEW).write_bytes(PNG_MAGIC)
    with pytest.raises(outputs.OutputRefused, match="top_view.png, which map build"):
        outputs.OutputFolder(lone, "map build", flag="--out", overwrite=True,
                             layout=map_cli.MAP_LAYOUT).check()


def test_empty_photo_folder_and_too_few_keypoints_are_errors(small_photos, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "map"
    code, _, err = run_map(["build", "--images", empty, "--out", out], capsys)
    line = one_error_line(err)
    assert code == 2 and f"--images {empty}" in line and "0 readable photo(s)" in line
    code, _, err = run_map(["build", "--images", small_photos, "--out", out,
                            "--max-keypoints", 5], capsys)
    line = one_error_line(err)
    assert code == 2 and "--max-keypoints 5" in line and f"at least {build.MIN_KEYPOINTS}" in line
    assert sorted(path.name for path in tmp_path.iterdir()) == ["empty"]


def test_minimum_keypoints_is_the_pose_acceptance_rule():
    """A map photo with fewer keypoints than a pose needs inliers can never localise."""
    try:
        from a2gnn_jax.inference.recipe import MIN_INLIERS
    except ImportError:                 # before the recipe module: localize held it
        MIN_INLIERS = localize.MIN_INLIERS
    assert build.MIN_KEYPOINTS == MIN_INLIERS


def test_truncated_jpeg_is_named_among_the_unreadable(small_photos, tmp_path):
    data = (small_photos / FOX_PHOTOS[0]).read_bytes()
    (tmp_path / "whole.jpg").write_bytes(data)
    (tmp_path / "cut.jpg").write_bytes(data[:len(data) // 2])
    (tmp_path / "text.png").write_bytes(b"not an image")
    # OpenCV alone decodes the cut file (the top half): the check must decode it in full.
    assert cv2.imread(str(tmp_path / "cut.jpg")) is not None
    readable, unreadable = build.readable_images(tmp_path)
    assert readable == ["whole.jpg"]
    assert unreadable == {"cut.jpg": "truncated or corrupt image file",
                          "text.png": "not a readable image"}


# ------------------------------------------------------------------------------ killed runs
KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    from a2gnn_jax import outputs
    folder = outputs.OutputFolder(sys.argv[1], "map build", flag="--out")
    with folder.staged() as staging:
        (staging / "map.npz").write_bytes(b"half")
        os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_build_leaves_staging_that_the_next_run_removes(tmp_path, capsys):
    out = tmp_path / "map"
    killed = subprocess.run([sys.executable, "-c", KILLED_RUN, str(out)], cwd=REPO_ROOT)
    assert killed.returncode == -signal.SIGKILL
    left = [path for path in tmp_path.iterdir() if path.name.startswith(".map.a2gnn-staging-")]
    assert len(left) == 1 and (left[0] / "map" / "map.npz").read_bytes() == b"half"
    assert not out.exists()

    # A live run's staging is left alone (and reported); a dead one's is removed.
    with subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) as live:
        try:
            running = tmp_path / ".map.a2gnn-staging-live"
            running.mkdir()
            (running / outputs.STAGING_MARKER).write_text(json.dumps(
                dict(tool="map build", target="map", pid=live.pid,
                     host=__import__("socket").gethostname())))
            empty = tmp_path / "empty"
            empty.mkdir()
            code, _, err = run_map(["build", "--images", empty, "--out", out], capsys)
        finally:
            live.kill()
    assert code == 2 and f"--images {empty}" in one_error_line(err)
    assert f"note: removed {left[0]}, left by an interrupted map build run" in err
    assert f"{running} belongs to a map build run (pid {live.pid}" in err
    assert not left[0].exists() and running.is_dir()


def test_an_old_output_moved_aside_by_a_killed_run_is_put_back(tmp_path):
    out = tmp_path / "map"
    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True)
    dead_pid = int(finished.stdout)
    aside = tmp_path / ".map.a2gnn-old-xyz"
    (aside / "map").mkdir(parents=True)
    (aside / "map" / mapfile.FILE_NAME).write_bytes(b"the earlier map")
    (aside / outputs.STAGING_MARKER).write_text(json.dumps(
        dict(tool="map build", target="map", pid=dead_pid,
             host=__import__("socket").gethostname())))
    notes = outputs.clean_stale_staging(out)
    assert (out / mapfile.FILE_NAME).read_bytes() == b"the earlier map"
    assert not aside.exists()
    assert any("put back" in note for note in notes)
    # A hidden folder of an older version (no marker) is reported, never removed.
    older = tmp_path / ".map.k2j3h4"
    older.mkdir()
    (older / "x").write_text("?")
    assert any(str(older) in note for note in outputs.clean_stale_staging(out))
    assert (older / "x").read_text() == "?"


# ------------------------------------------------------------------------------ convert
@pytest.fixture(scope="module")
def reference_checkpoint() -> pathlib.Path:
    return require_shared("parity") / "reference.ckpt"


def run_convert(argv, capsys) -> tuple[int, str, str]:
    code = convert.main(list(map(str, argv)))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("overwrite", [False, True])
def test_convert_keeps_a_folder_without_a_checkpoint(reference_checkpoint, tmp_path, capsys,
                                                     overwrite):
    destination = tmp_path / "DIR"
    destination.mkdir()
    (destination / "plan.md").write_text("my plan")
    before = snapshot(tmp_path)
    code, _, err = run_convert([reference_checkpoint, destination]
                               + (["--overwrite"] if overwrite else []), capsys)
    assert code == 2
    line = one_error_line(err)
    assert str(destination) in line and "plan.md" in line and "pass --overwrite" not in line
    assert snapshot(tmp_path) == before


def test_convert_never_replaces_the_folder_of_its_source(reference_checkpoint, tmp_path,
                                                         capsys):
    destination = tmp_path / "DIR"
    destination.mkdir()
    source = destination / "reference.ckpt"
    source.write_bytes(reference_checkpoint.read_bytes())
    before = snapshot(tmp_path)
    code, _, err = run_convert([source, destination, "--overwrite"], capsys)
    line = one_error_line(err)
    assert code == 2 and "holds SRC" in line and str(source) in line
    assert snapshot(tmp_path) == before


def test_convert_replaces_its_own_checkpoints_only(reference_checkpoint, tmp_path, capsys):
    destination = tmp_path / "converted"
    assert run_convert([reference_checkpoint, destination], capsys)[0] == 0
    params, _, extra = orbax_io.restore_params(destination)
    assert json.loads((destination / outputs.MARKER).read_text())["tool"] == "convert"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["converted"]   # no staging

    # A checkpoint from before the marker (exactly params/, model.yaml, extra.json).
    (destination / outputs.MARKER).unlink()
    code, _, err = run_convert([reference_checkpoint, destination, "--overwrite"], capsys)
    assert code == 0, err
    again, config, _ = orbax_io.restore_params(destination)
    plain = orbax_io.save_params(tmp_path / "plain", params, config)    # what orbax_io writes
    assert sorted(path.name for path in destination.iterdir()) == sorted(
        [outputs.MARKER] + [path.name for path in plain.iterdir()])
    shutil.rmtree(plain)

    (destination / "README.txt").write_text("what these weights are")
    before = snapshot(tmp_path)
    code, _, err = run_convert([reference_checkpoint, destination, "--overwrite"], capsys)
    line = one_error_line(err)
    assert code == 2 and "README.txt" in line and "pass --overwrite" not in line
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------------------ prepare
@pytest.fixture
def prepare_project(tmp_path) -> pathlib.Path:
    fox = require_shared("data/fox")
    root = tmp_path / "P"
    (root / "images").mkdir(parents=True)
    for name in PREPARE_IMAGES:
        os.symlink(fox / "images" / name, root / "images" / name)
    (root / "notes.txt").write_text("the user's notes")
    return root


def run_prepare(argv, capsys) -> tuple[int, str, str]:
    fox = require_shared("data/fox")
    code = prepare.main(["colmap", "--model", str(fox / "sparse/0")] + list(map(str, argv)))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("overwrite", [False, True])
@pytest.mark.parametrize("out", ["P", "P/images", "mine"])
def test_prepare_refuses_inputs_and_folders_of_other_files(prepare_project, tmp_path, capsys,
                                                           out, overwrite):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "datasets.yml").write_text("mine: {}\n")
    before = snapshot(tmp_path)
    out_path = tmp_path / out
    code, _, err = run_prepare(["--images", prepare_project / "images", "--out", out_path]
                               + (["--overwrite"] if overwrite else []), capsys)
    assert code == 2
    line = one_error_line(err)
    assert f"--out {out_path}" in line and "pass --overwrite" not in line
    assert ("--images" in line) if out != "mine" else ("datasets.yml" in line)
    assert snapshot(tmp_path) == before


def test_prepare_writes_then_replaces_its_own_dataset(prepare_project, tmp_path, capsys):
    out = tmp_path / "dataset"
    argv = ["--images", prepare_project / "images", "--out", out, "--topk", 2,
            "--query-every", 4, "--max-keypoints", 256]
    code, stdout, err = run_prepare(argv, capsys)
    assert code == 0, err
    config = gomatch_format.read_dataset_config(out / "datasets.yml", "P")
    (scene,) = gomatch_format.load_scenes(out, config, "test")
    assert len(scene.images) == len(PREPARE_IMAGES)
    # The yml's data_dir leads from the dataset to the photos (not to the staging folder).
    assert all((out / config.data_dir / record.name).is_file()
               for record in scene.images.values())
    assert json.loads((out / outputs.MARKER).read_text())["tool"] == "prepare colmap"

    code, _, err = run_prepare(argv, capsys)
    assert code == 2 and "pass --overwrite" in one_error_line(err)
    code, _, err = run_prepare(argv + ["--split", "val", "--overwrite"], capsys)
    assert code == 0, err
    splits = gomatch_format.read_dataset_config(out / "datasets.yml", "P").splits
    assert set(splits) == {"test", "val"}            # --overwrite adds to its own dataset

    (out / "data_processed" / "my_split.txt").write_text("mine")
    before = snapshot(tmp_path)
    code, _, err = run_prepare(argv + ["--overwrite"], capsys)
    line = one_error_line(err)
    assert code == 2 and "data_processed/my_split.txt" in line
    assert snapshot(tmp_path) == before


def test_prepare_empty_images_and_too_few_keypoints_are_errors(tmp_path, capsys):
    empty = tmp_path / "images"
    empty.mkdir()
    out = tmp_path / "dataset"
    code, _, err = run_prepare(["--images", empty, "--out", out, "--max-keypoints", 5], capsys)
    line = one_error_line(err)
    assert code == 2 and "--max-keypoints 5" in line
    assert f"fewer than {gomatch_format.MIN_KEYPOINTS}" in line
    code, _, err = run_prepare(["--images", empty, "--out", out], capsys)
    line = one_error_line(err)
    assert code == 1 and f"--images {empty}" in line and "67 missing" in line
    assert sorted(path.name for path in tmp_path.iterdir()) == ["images"]


# ------------------------------------------------------------------------------ plot
@pytest.fixture
def workdir(tmp_path) -> pathlib.Path:
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.jsonl").write_text("".join(
        json.dumps(dict(step=step, loss=1.0 / step)) + "\n" for step in range(1, 6)))
    return folder


def test_plot_replaces_an_image_only_with_overwrite(workdir, capsys):
    curves = workdir / "curves.png"
    assert plot.main([str(workdir)]) == 0
    first = curves.read_bytes()
    assert first.startswith(PNG_MAGIC)
    capsys.readouterr()
    curves.write_bytes(first + b"\x00")                 # mark it
    assert plot.main([str(workdir)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--out {curves} exists; pass --overwrite" in line
    assert curves.read_bytes() == first + b"\x00"
    assert plot.main([str(workdir), "--overwrite"]) == 0
    assert curves.read_bytes().startswith(PNG_MAGIC) and curves.read_bytes() != first + b"\x00"
    assert sorted(path.name for path in workdir.iterdir()) == ["curves.png", "metrics.jsonl"]


@pytest.mark.parametrize("name", ["notes.png", "metrics.jsonl", "report.txt"])
def test_plot_never_replaces_what_it_does_not_write(workdir, capsys, name):
    target = workdir / name
    if not target.exists():
        target.write_text("the user's text")
    before = snapshot(workdir)
    assert plot.main([str(workdir), "--out", str(target), "--overwrite"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(target) in line and "pass --overwrite" not in line
    assert snapshot(workdir) == before


# ------------------------------------------------------------------------------ evaluate
@pytest.fixture(scope="module")
def oracle_results() -> dict:
    from a2gnn_jax import evaluation
    dataset = evaluation.synthetic_dataset(2, seed=0, max_keypoints=60)
    return evaluation.run_benchmark([evaluation.OracleMatcher()], dataset, topks=(1,),
                                    progress=False)


def test_evaluation_output_folder_replaces_only_its_own_results(oracle_results, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.md").write_text("# my own results")
    (out / "data.csv").write_text("1,2")
    before = snapshot(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(outputs.OutputRefused, match="results.md was not written by an") as error:
            report.write_results(oracle_results, out, overwrite=overwrite)
        assert "pass --overwrite" not in str(error.value)
    assert snapshot(tmp_path) == before

    fresh = tmp_path / "fresh"
    (fresh / "keep").mkdir(parents=True)
    (fresh / "keep" / "mine.txt").write_text("beside the results")
    paths = report.write_results(oracle_results, fresh)
    assert sorted(path.name for path in paths) == ["recall_curves.png", "results.json",
                                                   "results.md"]
    with pytest.raises(outputs.OutputRefused, match="pass --overwrite"):
        report.write_results(oracle_results, fresh)
    report.write_results(oracle_results, fresh, overwrite=True)
    assert (fresh / "keep" / "mine.txt").read_text() == "beside the results"
    assert json.loads((fresh / "results.json").read_text())["runs"]

    # Results from before the marker: a folder holding only the evaluation's files.
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    for name in ("results.json", "results.md"):
        (legacy / name).write_text((fresh / name).read_text())
    assert report.check_output_dir(legacy, overwrite=True) == legacy
    (legacy / "notes.txt").write_text("mine")
    with pytest.raises(outputs.OutputRefused, match="results.json, results.md was not"):
        report.check_output_dir(legacy, overwrite=True)


# ------------------------------------------------------------------------------ the rules
@pytest.mark.parametrize("a, b, expected", [
    ("P", "P", "is"), ("P", "P/images", "holds"), ("P/images/map", "P/images", "is inside"),
    ("P/map", "P/images", None), ("P/images2", "P/images", None)])
def test_relation_of_paths(tmp_path, a, b, expected):
    assert outputs.relation(tmp_path / a, tmp_path / b) == expected


def test_relation_sees_through_links(tmp_path):
    (tmp_path / "photos").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "photos")
    assert outputs.relation(tmp_path / "link", tmp_path / "photos") == "is"
    assert outputs.relation(tmp_path / "photos", tmp_path / "link" / "x") == "holds"


def test_work_folder_made_by_the_tool_is_removed_one_given_is_kept(tmp_path):
    made = outputs.WorkFolder(tmp_path / "made", "t", flag="--work",
                              layout=map_cli.WORK_LAYOUT)
    made.create()
    (made.path / build.DATABASE_NAME).write_bytes(b"db")
    (made.path / "sparse" / "0").mkdir(parents=True)
    assert made.remove() == [] and not made.path.exists()

    given = tmp_path / "given"
    given.mkdir()
    work = outputs.WorkFolder(given, "t", flag="--work", layout=map_cli.WORK_LAYOUT)
    work.create()
    (given / build.DATABASE_NAME).write_bytes(b"db")
    (given / "arrived.txt").write_text("written by the user during the run")
    notes = work.remove()
    assert given.is_dir() and [path.name for path in given.iterdir()] == ["arrived.txt"]
    assert "arrived.txt" in notes[0]


def test_kept_work_folder_is_replaced_only_with_overwrite(tmp_path):
    kept = outputs.WorkFolder(tmp_path / "work", "map build", flag="--work",
                              layout=map_cli.WORK_LAYOUT)
    kept.create()
    (kept.path / build.DATABASE_NAME).write_bytes(b"db")      # --keep-work: not removed
    again = outputs.WorkFolder(tmp_path / "work", "map build", flag="--work",
                               layout=map_cli.WORK_LAYOUT)
    with pytest.raises(outputs.OutputRefused, match="earlier work folder of map build; pass"):
        again.check()
    again.overwrite = True
    again.create()
    assert sorted(path.name for path in again.path.iterdir()) == [outputs.MARKER]
    # A work folder is not a map: `--out` of it is refused even with --overwrite.
    with pytest.raises(outputs.OutputRefused, match=r"is an output of map build \(work folder\)"):
        outputs.OutputFolder(tmp_path / "work", "map build", flag="--out", overwrite=True,
                             layout=map_cli.MAP_LAYOUT).check()


def test_plot_refuses_a_format_matplotlib_cannot_write_before_drawing(workdir, capsys):
    out = workdir / "curves.xyz"
    assert plot.main([str(workdir), "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--out {out}" in line and "'xyz'" in line and "png" in line
    assert not out.exists()
