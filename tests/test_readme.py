"""Every command of the ```bash blocks of README.md and of the docs a user follows step by
step (USER_DOCS: getting started, localising your photos, training) is run here, or mapped
to the test that runs it.

Each line of a bash block is a command (`a && b` are two). A command is
- RUN_HERE: the README text, with the fixture substitutions below, run as a subprocess
  (`python` -> `sys.executable`, so the real entry points are used) in a temporary
  workspace, then checked against an independent reference (the shared fixtures, the
  COLMAP model, the README's own claims);
- COVERED_ELSEWHERE: mapped to the test that exercises the same CLI path on fixture data
  in the default run (the real command may also run here under `slow`);
- NOT_RUN: the set-up's pip lines (CI runs them: .ci/run), and the commands that need
  what CI has not (a GPU, a second host, the prepared real scenes, minutes of training for
  a figure), each with its reason;
- TEST_COMMAND: the README's test command, checked to be exactly the command .ci/run runs.
A README command in none of these fails `test_every_readme_command_is_accounted_for`, and
a table entry that is no longer a README command fails too.

The workspace stands in for the repository root the README's commands are run from:
`configs/` is linked, `evaluate.py` and `train.py` are copied (evaluate.py finds the
shipped weights beside itself), and relative outputs (`weights/`, `runs/`, `prepared/`,
`outputs/`, `poses.txt`) land in it. Substitutions (`substitute`):
- `../shared/...`      -> the shared fixture root of tests/conftest.py;
- `a2gnn_best.ckpt`    -> `<shared>/parity/reference.ckpt` (not the released weights);
- `DATA_ROOT`          -> `DATA_ROOT/` in the workspace, holding a link to
  `<shared>/released_format/fox/data_processed`; after the README's `cp` it also gets the
  fox entry of that folder's datasets.yml, and `--dataset-entry megadepth` becomes
  `fox` (the released-format fixture stands in for MegaDepth; training gets the same
  through `--set data.{train,val}.0.*` overrides, see FOX_FOR_MEGADEPTH);
- `MAP/...`            -> `<shared>/data/fox/...`;
- `new/*.jpg`          -> `new/` in the workspace holding two fox images (expanded as the
  shell would);
- `weights/a2gnn`, `weights/gomatch` -> the shipped weights when the repository has
  `weights/a2gnn/`, else the reference checkpoints converted into the workspace.
"""
from __future__ import annotations

import ast
import dataclasses
import fnmatch
import glob
import json
import math
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import sys
from typing import Callable

import numpy as np
import pytest
import yaml

from conftest import REPO_ROOT, default_xla_env, is_heavy, require_shared

README = REPO_ROOT / "README.md"
# The docs whose commands a user runs as written; the other docs' commands reproduce
# figures on data CI does not have (docs/results.md names it beside each).
USER_DOCS = (README, REPO_ROOT / "docs/getting-started.md",
             REPO_ROOT / "docs/localize-your-photos.md", REPO_ROOT / "docs/training.md")
CI_SCRIPT = REPO_ROOT / ".ci" / "run"


# ------------------------------------------------------------------ the README's commands
def readme_commands(text: str) -> list[str]:
    """The commands of the ```bash blocks, in order: one per line, `&&` chains split."""
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                commands += [" ".join(part.split()) for part in line.split("&&")]
    return commands


README_COMMANDS = readme_commands(README.read_text())
COMMANDS = [command for doc in USER_DOCS for command in readme_commands(doc.read_text())]


# ------------------------------------------------------------------ the workspace
@dataclasses.dataclass
class Completed:
    argv: list[str]
    cwd: pathlib.Path
    returncode: int
    stdout: str
    stderr: str

    def tail(self, chars: int = 3000) -> str:
        return (f"$ {shlex.join(self.argv)}\n--- stdout\n{self.stdout[-chars:]}"
                f"\n--- stderr\n{self.stderr[-chars:]}")


class Workspace:
    """A temporary stand-in for the repository root; runs each README command once."""

    def __init__(self, root: pathlib.Path, shared: pathlib.Path):
        self.root, self.shared = root, shared
        self.results: dict[str, Completed] = {}
        # A compilation cache shared by the commands: the two tiny A2-GNN trainings compile
        # the same functions, the second then takes seconds instead of half a minute.
        self.env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(root / ".jax_cache"),
                        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
        (root / "configs").symlink_to(REPO_ROOT / "configs")
        for script in ("evaluate.py", "train.py"):
            shutil.copy(REPO_ROOT / script, root / script)
        data_root = root / "DATA_ROOT"
        data_root.mkdir()
        (data_root / "data_processed").symlink_to(self.fox_released / "data_processed")
        new = root / "new"
        new.mkdir()
        for name in NEW_IMAGES:
            shutil.copy(shared / "data/fox/images" / name, new / name)

    @property
    def fox_released(self) -> pathlib.Path:
        return self.shared / "released_format/fox"

    def substitute(self, command: str) -> list[str]:
        argv = shlex.split(command)
        out = []
        for index, token in enumerate(argv):
            if index == 0 and token == "python":
                token = sys.executable
            elif token.startswith("../shared/"):
                token = str(self.shared / token.removeprefix("../shared/"))
            elif token == "a2gnn_best.ckpt":
                token = str(self.shared / "parity/reference.ckpt")
            elif token.startswith("MAP/"):
                token = str(self.shared / "data/fox" / token.removeprefix("MAP/"))
            elif token == "megadepth" and argv[index - 1] == "--dataset-entry":
                token = "fox"
            if "*" in token:
                matches = sorted(glob.glob(token, root_dir=self.root))
                assert matches, f"{token}: no file in the workspace"
                out += matches
            else:
                out.append(token)
        return out

    def run(self, command: str, extra: tuple[str, ...] = (), timeout: int = 900) -> Completed:
        """The README command (substituted, `extra` appended), run once per workspace."""
        if command not in self.results:
            argv = self.substitute(command) + list(extra)
            # Parity is proven for the program users run: XLA at its default level.
            env = default_xla_env(self.env) if "a2gnn_jax.parity" in argv else self.env
            completed = subprocess.run(argv, cwd=self.root, env=env, capture_output=True,
                                       text=True, timeout=timeout)
            self.results[command] = Completed(argv, self.root, completed.returncode,
                                              completed.stdout, completed.stderr)
        return self.results[command]

    def provide_weights(self) -> None:
        """weights/a2gnn and weights/gomatch: shipped, or converted reference checkpoints."""
        from a2gnn_jax import convert
        weights = self.root / "weights"
        weights.mkdir(exist_ok=True)
        shipped = REPO_ROOT / "weights"
        for name, fixture in (("a2gnn", "parity"), ("gomatch", "parity_gomatch")):
            if (weights / name).exists():
                continue
            if (shipped / "a2gnn").is_dir():
                if (shipped / name).is_dir():
                    (weights / name).symlink_to(shipped / name)
            else:
                assert convert.main([str(self.shared / fixture / "reference.ckpt"),
                                     str(weights / name)]) == 0


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Workspace:
    return Workspace(tmp_path_factory.mktemp("readme"), require_shared(""))


# Two map images stand in for the user's new images (the first two `--query-every 8` picks).
NEW_IMAGES = ("0001.jpg", "0009.jpg")

# Speed flags: a tiny network, batch 2, one 64-point pad size, 2 steps with one validation
# at the end. The CLI path (config, overrides, data, train step, validation, checkpoints,
# params export) is the paper run's; only the sizes differ.
TINY_TRAINING = ("train.steps=2", "train.batch_size=2", "train.val_batch_size=2",
                 "train.eval_every=2", "train.log_every=1", "data.npts=[32,64]",
                 "data.buckets=[64]", "data.val_npts=[10,64]", "data.val_buckets=[64]")
TINY_NETWORK = "feature_dim: 16, encoder_blocks: 1, classifier_blocks: 1"


def tiny_training(base_model: str) -> tuple[str, ...]:
    return ("--no-progress", "--set", *TINY_TRAINING,
            f"model={{base: {base_model}, {TINY_NETWORK}}}")


# The fox fixture stands in for the MegaDepth entry of configs/datasets.yml: its only split
# ("test", 17 queries) serves as both the training and the validation split.
FOX_FOR_MEGADEPTH = tuple(f"data.{part}.0.{key}={value}" for part in ("train", "val")
                          for key, value in (("dataset", "fox"), ("split", "test"),
                                             ("datasets_yml", "DATA_ROOT/datasets.yml")))
FOX_QUERIES = 17


def add_fox_entry(workspace: Workspace) -> None:
    """Appends the fox fixture's datasets.yml entry to DATA_ROOT/datasets.yml (once), its
    image folder made absolute (the workspace is not where the fixture lies)."""
    target = workspace.root / "DATA_ROOT/datasets.yml"
    entries = yaml.safe_load(target.read_text())
    if "fox" in entries:
        return
    fox = yaml.safe_load((workspace.fox_released / "datasets.yml").read_text())["fox"]
    fox["data_dir"] = str((workspace.fox_released / fox["data_dir"]).resolve())
    target.write_text(target.read_text() + "\n" + yaml.safe_dump({"fox": fox}))


# ------------------------------------------------------------------ helpers of the checks
def written_results(completed: Completed) -> pathlib.Path:
    """The results.json that evaluate.py says it wrote."""
    line = next(line for line in completed.stdout.splitlines() if line.startswith("wrote "))
    return completed.cwd / line.removeprefix("wrote ").split(", ")[0]


def metrics_rows(workdir: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()
            if line.strip()]


# The recipes as the docs state them (docs/evaluation.md, "Recipes"), written out here
# rather than read from a2gnn_jax/inference/recipe.py: the resolved fields a results file
# must record for each.
PROTOCOL_RECIPE = {"name": "reference", "merge": "after", "pose_solver": "ap3p",
                   "ransac_iterations": 1000, "refine_pose": False, "query_rolls": [],
                   "prune_query": 0, "second_round": False}
ACCURATE_RECIPE = {"name": "accurate", "topk": 1, "merge": "after", "pose_solver": "colmap",
                   "ransac_iterations": 100000, "refine_pose": True,
                   "query_rolls": [-12.0, 0.0, 12.0], "prune_query": 256,
                   "second_round": False}
LOCALIZE_RECIPE = {"name": "default", "topk": 10, "merge": "best", "pose_solver": "colmap",
                   "ransac_iterations": 10000, "refine_pose": True, "query_rolls": [],
                   "prune_query": 0, "second_round": True}


def assert_recipe(recorded: dict, expected: dict, where: str) -> None:
    """The resolved recipe a results file records holds the documented fields."""
    assert isinstance(recorded, dict), f"{where}: no recipe recorded"
    got = {key: recorded.get(key) for key in expected}
    if isinstance(got.get("query_rolls"), list):
        got["query_rolls"] = [float(angle) for angle in got["query_rolls"]]
    assert got == expected, f"{where}: recipe {got}, documented {expected}"


def assert_runs_record(results: dict, expected: dict) -> None:
    """Every run of a results.json records the recipe it was solved with (docs)."""
    for run in results["runs"]:
        assert_recipe(run.get("recipe", results.get("recipe")), expected,
                      f"results.json run {run['checkpoint']} top-{run['topk']}")


def assert_oracle_runs_match_reference(runs: list[dict], official: dict) -> None:
    for run in runs:
        reference = official["topk"][str(run["topk"])]
        assert run["merge"] == "after"
        assert run["n_queries"] == reference["n_queries"] and run["failed"] == reference["failed"]
        assert run["mean_n3d"] == pytest.approx(reference["mean_n3d"])
        assert run["mean_gt_matches"] == pytest.approx(np.mean(reference["n_gt"]))
        np.testing.assert_allclose([run["auc_px"][k] for k in ("1", "5", "10")],
                                   reference["reproj_auc_1_5_10_px"], atol=0.05)


def assert_trained(workdir: pathlib.Path, done: Completed, base_model: str,
                   val_queries: int | None = None) -> None:
    """Two steps logged, one validation, the best parameters exported with the model asked for."""
    rows = metrics_rows(workdir)
    assert [row["step"] for row in rows] == [1, 2]
    assert all(math.isfinite(row["loss"]) for row in rows)
    assert math.isfinite(rows[-1]["val_loss"])
    if val_queries is not None:
        assert rows[-1]["val_n_queries"] == val_queries
    assert "trained to step 2" in done.stdout
    model = yaml.safe_load((workdir / "params/model.yaml").read_text())
    expected = yaml.safe_load((REPO_ROOT / "configs" / f"{base_model}.yaml").read_text())
    expected.update(yaml.safe_load(f"{{{TINY_NETWORK}}}"))
    assert {key: model.get(key) for key in expected} == expected
    # "usable as --checkpoint"
    from a2gnn_jax.convert import load_any_checkpoint
    _, config = load_any_checkpoint(workdir / "params")
    assert config.feature_dim == expected["feature_dim"]


# ------------------------------------------------------------------ the checks, per command
def check_shipped_benchmark(ws: Workspace, done: Completed) -> None:
    """The demo (docs/getting-started.md): both shipped networks, then the oracle (and
    SIFT where the scene keeps descriptors), the table's columns, the reference recipe."""
    results = json.loads(written_results(done).read_text())
    expected = [f"weights/{name}" for name in ("a2gnn", "gomatch")
                if (ws.root / "weights" / name).is_dir()]
    labels = [run["checkpoint"] for run in results["runs"]]
    baselines = ("oracle", "sift_mutual_nn")
    networks = [label for label in labels if label not in baselines]
    assert "oracle" in labels and labels[:len(networks)] == networks
    assert [pathlib.Path(label).relative_to(ws.root.resolve()).as_posix()
            for label in networks] == expected
    assert len({run["n_queries"] for run in results["runs"]}) == 1
    for column in ("AUC 1/5/10 px", "R err q25/50/75", "t err q25/50/75", "recall", "matches",
                   "failed", "ms/query"):
        assert column in done.stdout, column
    # The oracle row is the protocol's upper bound for the networks (docs).
    oracle = next(run for run in results["runs"] if run["checkpoint"] == "oracle")
    assert all(run["auc_px"]["10"] <= oracle["auc_px"]["10"] + 1e-6
               for run in results["runs"] if run["checkpoint"] in networks)
    assert_runs_record(results, PROTOCOL_RECIPE)


def check_convert(ws: Workspace, done: Completed) -> None:
    """The orbax directory holds what the checkpoint reader gives straight from the .ckpt."""
    import jax
    from a2gnn_jax.checkpoints import orbax_io
    from a2gnn_jax.convert import load_any_checkpoint
    assert re.search(r"^architecture:\s+a2gnn\b", done.stdout, flags=re.M), done.stdout
    params, config, _ = orbax_io.restore_params(ws.root / "weights/a2gnn_official")
    direct, direct_config = load_any_checkpoint(ws.shared / "parity/reference.ckpt")
    assert config == direct_config
    flat, flat_direct = (jax.tree_util.tree_flatten_with_path(tree)[0] for tree in (params, direct))
    assert [path for path, _ in flat] == [path for path, _ in flat_direct]
    for (path, leaf), (_, leaf_direct) in zip(flat, flat_direct):
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(leaf_direct), err_msg=str(path))


def check_parity(ws: Workspace, done: Completed) -> None:
    last = done.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"parity: 1 cases, worst rel error \S+ \(10x12/\S+\), "
                        r"matches identical: yes", last), last


def check_datasets_copy(ws: Workspace, done: Completed) -> None:
    copied = ws.root / "DATA_ROOT/datasets.yml"
    assert copied.read_bytes() == (REPO_ROOT / "configs/datasets.yml").read_bytes()
    # The doc that gives the copy command states the split sizes.
    guide = REPO_ROOT / "docs/getting-started.md"
    claimed = re.search(r"(\d+) / (\d+) / (\d+)\s+MegaDepth scenes", guide.read_text())
    assert claimed, f"{guide.name} no longer states the MegaDepth split sizes"
    splits = yaml.safe_load(copied.read_text())["megadepth"]["splits"]
    sizes = [len(set(splits[name])) for name in ("train", "val", "test")]
    assert sizes == [int(number) for number in claimed.groups()]


# The rows of a network run on fox: the checkpoint, then the oracle and SIFT baselines (fox
# keeps SIFT descriptors).
FOX_MATCHERS = ("weights/a2gnn_official", "oracle", "sift_mutual_nn")


def check_network_on_fox(ws: Workspace, done: Completed) -> None:
    results_json = written_results(done)
    results = json.loads(results_json.read_text())
    official = json.loads((ws.fox_released / "official_oracle.json").read_text())
    labels = [(run["checkpoint"], run["topk"]) for run in results["runs"]]
    assert labels == [(label, topk) for label in FOX_MATCHERS for topk in (1, 10)]
    assert_oracle_runs_match_reference(
        [run for run in results["runs"] if run["checkpoint"] == "oracle"], official)
    for run in results["runs"]:
        assert run["n_queries"] == FOX_QUERIES and list(run["per_scene"]) == ["fox"]
    for name in ("results.json", "results.md", "recall_curves.png"):     # the docs' list
        assert (results_json.parent / name).stat().st_size > 0, name
    assert_runs_record(results, PROTOCOL_RECIPE)


def check_accurate_on_fox(ws: Workspace, done: Completed) -> None:
    """`--recipe accurate`: top-1 only, every row solved and recorded with the recipe."""
    results = json.loads(written_results(done).read_text())
    labels = [(run["checkpoint"], run["topk"]) for run in results["runs"]]
    assert labels == [(label, 1) for label in FOX_MATCHERS]
    for run in results["runs"]:
        assert run["n_queries"] == FOX_QUERIES and list(run["per_scene"]) == ["fox"]
    assert_runs_record(results, ACCURATE_RECIPE)


def check_outlier_sweep(ws: Workspace, done: Completed) -> None:
    results_json = written_results(done)
    results = json.loads(results_json.read_text())
    after = done.argv[done.argv.index("--outlier-rates") + 1:]
    rates = [float(rate) for rate in after[:next(
        (i for i, token in enumerate(after) if token.startswith("--")), len(after))]]
    assert rates
    sweep = {}
    for run in results["outlier_rate_runs"]:
        assert run["topk"] == 1 and run["merge"] == "before" and run["n_queries"] == FOX_QUERIES
        sweep.setdefault(run["checkpoint"], []).append(run["outlier_rate"])
    assert sweep == {label: rates for label in FOX_MATCHERS}
    assert (results_json.parent / "auc_vs_outlier_rate.png").stat().st_size > 0


def check_oracle(ws: Workspace, done: Completed) -> None:
    results = json.loads(written_results(done).read_text())
    official = json.loads((ws.fox_released / "official_oracle.json").read_text())
    labels = [(run["checkpoint"], run["topk"]) for run in results["runs"]]
    assert labels == [("oracle", 1), ("oracle", 10)]
    assert_oracle_runs_match_reference(results["runs"], official)
    assert_runs_record(results, PROTOCOL_RECIPE)     # evaluate.py's default recipe


def check_quick_training(ws: Workspace, done: Completed) -> None:
    assert_trained(ws.root / "runs/quick", done, "a2gnn")


def check_plot(ws: Workspace, done: Completed) -> None:
    image = ws.root / "runs/quick/curves.png"
    assert done.stdout.strip() == "runs/quick/curves.png"
    assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def check_megadepth_training(base_model: str,
                             workdir: str) -> Callable[[Workspace, Completed], None]:
    def check(ws: Workspace, done: Completed) -> None:
        assert_trained(ws.root / workdir, done, base_model, val_queries=FOX_QUERIES)
    return check


def check_prepare(ws: Workspace, done: Completed) -> None:
    import pycolmap
    from a2gnn_jax.data import gomatch_format
    reconstruction = pycolmap.Reconstruction(str(ws.shared / "data/fox/sparse/0"))
    names = sorted(image.name for image in reconstruction.images.values())
    out = ws.root / "prepared/map"
    (entry,) = yaml.safe_load((out / "datasets.yml").read_text())
    config = gomatch_format.read_dataset_config(out / "datasets.yml", entry)
    (scene,) = gomatch_format.load_scenes(out, config, "test")
    assert sorted(record.name for record in scene.images.values()) == names
    # Default --query-every 8: every 8th image by name.
    assert [scene.images[i].name for i in scene.query_ids] == names[::8]


def check_localize(ws: Workspace, done: Completed) -> None:
    from a2gnn_jax import localize
    out = ws.root / "poses.txt"
    with open(ws.root / "poses_status.tsv") as stream:      # the name the README gives
        header, *rows = [line.rstrip("\n").split("\t") for line in stream]
    status = {row[header.index("name")]: dict(zip(header, row)) for row in rows}
    assert sorted(status) == [f"new/{name}" for name in NEW_IMAGES]
    # Copies of map images keep the map's camera (found by file name).
    assert all(row["intrinsics"] == "map" for row in status.values()), status
    poses = localize.read_poses(out)
    assert set(poses) == {name for name, row in status.items() if row["status"] == "localized"}
    for R, t in poses.values():
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.all(np.isfinite(t))
    # The resolved recipe beside the pose file (docs/localize-your-photos.md, "Outputs").
    recipe_file = ws.root / "poses_recipe.json"
    assert recipe_file.is_file(), "no poses_recipe.json beside poses.txt"
    assert_recipe(json.loads(recipe_file.read_text()), LOCALIZE_RECIPE, recipe_file.name)


# ------------------------------------------------------------------ the tables
@dataclasses.dataclass(frozen=True)
class RunHere:
    check: Callable[[Workspace, Completed], None]
    extra: tuple[str, ...] = ()          # appended to the README command (speed, stand-ins)
    needs: tuple[str, ...] = ()          # README commands whose outputs this one reads
    setup: Callable[[Workspace], None] | None = None
    slow: bool = False                   # heavy: `-m slow` only (COVERED_ELSEWHERE by default)
    xfail: str = ""                      # a README command known wrong: the fix it needs
    timeout: int = 900


CONVERT = "python -m a2gnn_jax.convert a2gnn_best.ckpt weights/a2gnn_official"
COPY_DATASETS = "cp configs/datasets.yml DATA_ROOT/"
QUICK_TRAINING = "python train.py --config configs/synthetic_quick.yaml --workdir runs/quick"

RUN_HERE: dict[str, RunHere] = {
    # The shipped weights (two networks) on the synthetic benchmark: 40 s measured.
    "python evaluate.py": RunHere(check_shipped_benchmark, setup=Workspace.provide_weights,
                                  slow=True, timeout=3600),
    CONVERT: RunHere(check_convert),
    # The smallest case, with gradients (the full run: test_parity_tool_all_cases, slow).
    "python -m a2gnn_jax.parity --checkpoint ../shared/parity/reference.ckpt "
    "--fixtures ../shared/parity": RunHere(check_parity, extra=("--cases", "10x12")),
    COPY_DATASETS: RunHere(check_datasets_copy),
    # The converted reference checkpoint on the 17 fox queries: 130 s measured (sweep: 260 s
    # under a load of 10 on the 2 cores).
    "python evaluate.py --checkpoint weights/a2gnn_official --data DATA_ROOT "
    "--dataset-entry megadepth --topk 1 10": RunHere(
        check_network_on_fox, extra=("--no-progress",), needs=(CONVERT, COPY_DATASETS),
        setup=add_fox_entry, slow=True, timeout=3600),
    "python evaluate.py --checkpoint weights/a2gnn_official --data DATA_ROOT "
    "--dataset-entry megadepth --topk 1 --outlier-rates 0 0.25 0.5 0.75 1": RunHere(
        check_outlier_sweep, extra=("--no-progress",), needs=(CONVERT, COPY_DATASETS),
        setup=add_fox_entry, slow=True, timeout=3600),
    # Six network passes per query on the 17 fox queries, LO-RANSAC 100000 trials.
    "python evaluate.py --checkpoint weights/a2gnn_official --data DATA_ROOT "
    "--dataset-entry megadepth --recipe accurate": RunHere(
        check_accurate_on_fox, extra=("--no-progress",), needs=(CONVERT, COPY_DATASETS),
        setup=add_fox_entry, slow=True, timeout=3600),
    "python evaluate.py --oracle --data ../shared/released_format/fox --topk 1 10": RunHere(
        check_oracle, extra=("--no-progress",)),
    QUICK_TRAINING: RunHere(check_quick_training, extra=tiny_training("a2gnn")),
    "python -m a2gnn_jax.plot runs/quick": RunHere(check_plot, needs=(QUICK_TRAINING,)),
    "python train.py --config configs/a2gnn_megadepth.yaml --workdir runs/a2gnn "
    "--set data.root=DATA_ROOT": RunHere(
        check_megadepth_training("a2gnn", "runs/a2gnn"),
        extra=tiny_training("a2gnn") + FOX_FOR_MEGADEPTH, needs=(COPY_DATASETS,),
        setup=add_fox_entry),
    "python train.py --config configs/gomatch_megadepth.yaml --workdir runs/gomatch "
    "--set data.root=DATA_ROOT": RunHere(
        check_megadepth_training("gomatch", "runs/gomatch"),
        extra=tiny_training("gomatch") + FOX_FOR_MEGADEPTH, needs=(COPY_DATASETS,),
        setup=add_fox_entry),
    # SIFT on the 67 fox images: 10 s measured.
    "python -m a2gnn_jax.prepare colmap --model MAP/sparse/0 --images MAP/images "
    "--out prepared/map": RunHere(check_prepare, slow=True),
    # Map detection on 67 images, then 2 queries against every database image: 50 s measured.
    "python -m a2gnn_jax.localize --map MAP/sparse/0 --map-images MAP/images "
    "--queries new/*.jpg --checkpoint weights/a2gnn --out poses.txt": RunHere(
        check_localize, setup=Workspace.provide_weights, slow=True, timeout=3600),
}

# README command pattern (fnmatch: `*` stands for the rest) -> the default-run test that
# exercises the same CLI path on fixture data.
COVERED_ELSEWHERE = {
    # The synthetic benchmark through run_benchmark with a network and the oracle.
    "python evaluate.py": "tests/test_evaluation.py::test_network_run_writes_every_output",
    # The same with top-k 1 and 2 and an outlier-rate sweep, every output file.
    "python evaluate.py --checkpoint weights/a2gnn_official --data DATA_ROOT *":
        "tests/test_evaluation.py::test_network_run_writes_every_output",
    "python -m a2gnn_jax.prepare colmap --model MAP/sparse/0 *":
        "tests/test_colmap_prepare.py::test_prepare_then_load_gives_sound_ground_truth",
    "python -m a2gnn_jax.localize --map MAP/sparse/0 *":
        "tests/test_localize.py::test_cli_poses_give_the_errors_evaluate_reports",
    # Build, localise (with --viz) and view on downscaled fox photos.
    "python -m a2gnn_jax.map build --images *":
        "tests/test_map.py::test_build_registers_the_photos_and_writes_the_map",
    "python -m a2gnn_jax.localize --map mymap --queries new/*.jpg --checkpoint *":
        "tests/test_map.py::test_localize_cli_against_the_map_with_pictures",
    # Without --checkpoint: the map's fine-tuned weights.
    "python -m a2gnn_jax.localize --map mymap --queries new/*.jpg --out *":
        "tests/test_finetune.py::test_localize_takes_the_maps_finetuned_weights_without_checkpoint",
    # Prepare the map's photos, train with a budget, validate the start, continue a run.
    "python -m a2gnn_jax.map finetune *":
        "tests/test_finetune.py::test_finetune_prepares_the_photos_trains_and_validates_the_start",
    "python -m a2gnn_jax.map view *":
        "tests/test_map.py::test_localize_cli_against_the_map_with_pictures",
}

NOT_RUN = {
    "pip install -e .": "the set-up; CI installs the project (.ci/run)",
    "pip install -e '.[test]'": "the set-up; CI installs the project (.ci/run)",
    "pip install -e '.[cuda]'": "the set-up on an NVIDIA GPU machine (CI has none)",
    # Its --cpu dry run (full parity, both precisions, training steps) is
    # tests/test_gpu_check.py, marked slow.
    "bash scripts/gpu_check.sh": "needs an NVIDIA GPU (CI has none)",
    # tests/test_distributed.py runs two such processes on 127.0.0.1.
    "python train.py --config configs/a2gnn_megadepth.yaml --workdir runs/a2gnn --coordinator 10.0.0.1:8476 --num-processes 2 --process-id 0": "needs a second host",
    "python train.py --config configs/a2gnn_megadepth.yaml --workdir runs/a2gnn --coordinator 10.0.0.1:8476 --num-processes 2 --process-id 1": "needs a second host",
    # docs/training.md: the commands behind its figures. The configs' CLI path runs here
    # (QUICK_TRAINING, the MegaDepth configs); these need the prepared real scenes and
    # earlier weights from git history, or minutes of training.
    "python train.py --config configs/synthetic_quick.yaml --workdir runs/quick15_float32 --set model.compute_dtype=float32": "a figure's 500-step run (minutes); QUICK_TRAINING runs the config",
    "python train.py --config configs/synthetic_quick.yaml --workdir runs/quick15_bfloat16 --set model.compute_dtype=bfloat16": "a figure's 500-step run (minutes); QUICK_TRAINING runs the config",
    "python -m a2gnn_jax.plot runs/quick15_float32 runs/quick15_bfloat16 --out docs/precision_curves.png": "needs the two runs above; writes a repository figure",
    "python train.py --config configs/real_a2gnn.yaml --workdir runs/real_a2gnn --set train.init_from=A2GNN_2550": "needs the prepared real scenes and the weights of commit 8b3a631",
    "python train.py --config configs/real_a2gnn.yaml --workdir runs/real_gomatch --set model=gomatch --set train.init_from=GOMATCH_2800 --set train.steps=2000 --set train.decay_steps=2000": "needs the prepared real scenes and the weights of commit b4e3af5",
    # docs/training.md, the generalist's run on nine scenes and its held-out evaluation.
    "python train.py --config configs/generalist_a2gnn.yaml --workdir runs/generalist_a2gnn --validate-start": "needs the prepared real scenes; 1500 steps (~25 minutes)",
    "for S in cyprus_arch freiburg_office llff_fern palm_desert_drone; do": "the loop over the prepared kept-apart scenes (docs/results.md prepares them)",
    "python evaluate.py --checkpoint weights/a2gnn --checkpoint runs/generalist_a2gnn/params --data data/kept/$S --recipe default --topk 1 10 --no-progress --out outputs/generalist/$S": "needs the run above and the prepared kept-apart scenes",
    "done": "the end of a loop over prepared scenes",
    "python experiments/kept_apart.py outputs/generalist/* --label shipped=weights/a2gnn --label generalist=runs/generalist_a2gnn/params --scene-px 5": "needs the evaluations above",
}

TEST_COMMAND = "python -m pytest -q"


def covering_test(command: str) -> str | None:
    """The COVERED_ELSEWHERE test of the pattern matching `command` (None: not covered)."""
    tests = {test for pattern, test in COVERED_ELSEWHERE.items()
             if fnmatch.fnmatchcase(command, pattern)}
    assert len(tests) <= 1, f"{command}: several covering tests {sorted(tests)}"
    return tests.pop() if tests else None


# ------------------------------------------------------------------ the tests
def test_commands_are_read_from_bash_blocks_only():
    text = ("intro `python not_this.py`\n```bash\npip install -e . && python a.py\n"
            "# a comment\n\npython b.py --x 1 \\\n    --y 2\n```\n"
            "```python\nprint('no')\n```\n```bash\ncp a  b/\n```\n")
    assert readme_commands(text) == ["pip install -e .", "python a.py",
                                     "python b.py --x 1 --y 2", "cp a b/"]


def test_readme_has_the_commands_of_every_section():
    # The README: the two set-up commands and photos -> map -> fine-tune -> poses in four.
    assert len(README_COMMANDS) >= 7, README_COMMANDS
    assert TEST_COMMAND in README_COMMANDS
    assert sum(command.startswith("python -m a2gnn_jax.map ") for command in README_COMMANDS) == 3
    assert any(command.startswith("python -m a2gnn_jax.localize ") for command in README_COMMANDS)
    assert len(COMMANDS) >= 10, COMMANDS
    for expected in (CONVERT, COPY_DATASETS, QUICK_TRAINING):
        assert expected in COMMANDS, expected


def unaccounted(commands: list[str]) -> list[str]:
    """The commands that the default run neither runs nor covers."""
    return [command for command in commands
            if command not in NOT_RUN and command != TEST_COMMAND
            and not (command in RUN_HERE and not RUN_HERE[command].slow)
            and covering_test(command) is None]


def test_every_readme_command_is_accounted_for():
    missing = unaccounted(COMMANDS)
    assert not missing, f"README commands neither run nor covered: {missing}"
    # A new command, or a changed one, is not covered by the entries of the old ones.
    assert unaccounted(["python evaluate.py --sift --data DATA_ROOT",
                        "python -m a2gnn_jax.plot runs/other"]) == [
        "python evaluate.py --sift --data DATA_ROOT", "python -m a2gnn_jax.plot runs/other"]
    stale = ([command for command in list(RUN_HERE) + list(NOT_RUN) if command not in COMMANDS]
             + [pattern for pattern in COVERED_ELSEWHERE
                if not any(fnmatch.fnmatchcase(command, pattern) for command in COMMANDS)])
    assert not stale, f"table entries that are no longer README commands: {stale}"


@pytest.mark.parametrize("test_id", sorted(set(COVERED_ELSEWHERE.values())))
def test_covering_tests_exist_and_run_by_default(test_id):
    path, name = test_id.split("::")
    tree = ast.parse((REPO_ROOT / path).read_text())
    (function,) = [node for node in tree.body
                   if isinstance(node, ast.FunctionDef) and node.name == name]
    markers = [ast.unparse(decorator) for decorator in function.decorator_list]
    assert not any("slow" in marker or "skip" in marker for marker in markers), markers
    assert not is_heavy(test_id), f"{test_id} is in the heavy tier (tests/conftest.py)"


def test_readme_test_command_is_what_ci_runs():
    ci_lines = [line.strip() for line in CI_SCRIPT.read_text().splitlines()]
    # The README's command (the default tier), then the heavier tier (tests/conftest.py).
    assert [line for line in ci_lines if line.startswith("python -m pytest")] == [
        TEST_COMMAND, TEST_COMMAND + " -m heavy"]
    # The README's install target is the one CI installs.
    (install,) = [line for line in ci_lines if line.startswith("python -m pip install")]
    readme_target = shlex.split("pip install -e '.[test]'")[-1]
    assert readme_target == shlex.split(install)[-1]
    assert "pip install -e '.[test]'" in README_COMMANDS


def _run_case(command: str):
    spec = RUN_HERE[command]
    marks = [pytest.mark.slow] if spec.slow else []
    if spec.xfail:
        marks.append(pytest.mark.xfail(strict=True, reason=spec.xfail))
    short = command.removeprefix("python ").removeprefix("-m a2gnn_jax.")
    return pytest.param(command, marks=marks, id=re.sub(r"[^\w.=-]+", "_", short))


@pytest.mark.parametrize("command", [_run_case(command) for command in RUN_HERE])
def test_readme_command_runs(command, workspace):
    spec = RUN_HERE[command]
    for earlier in spec.needs:
        done = workspace.run(earlier, RUN_HERE[earlier].extra)
        assert done.returncode == 0, done.tail()
    if spec.setup is not None:
        spec.setup(workspace)
    done = workspace.run(command, spec.extra, spec.timeout)
    assert done.returncode == 0, done.tail()
    spec.check(workspace, done)
