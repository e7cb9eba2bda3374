"""Fine-tuning the matcher on a map's own photos: `python -m a2gnn_jax.map finetune`.

    python -m a2gnn_jax.map finetune MAP --images DIR --checkpoint weights/a2gnn [--minutes 10]

A map made by `map build` (or `map export`) already holds what relocalisers that learn a
scene train on: posed photos of exactly the scene queries will come from. Every photo of
the map becomes a training query against its co-visible map photos (its keypoints, the
3D points of the others projected into them; the map's own SfM poses and tracks are the
ground truth), starting from the given weights; every `val_every`-th photo by name is
held back as a validation query against the others (training never sees it: the
training photos come from the model without it), and the checkpoint with the best validation
AUC@5px (top-1, COLMAP LO-RANSAC) is kept. Training stops when the time budget is spent
or after `patience` validations without improvement; the weights it started from are
validated first and compete, so a fine-tune that does not help keeps them.

Written into the map folder:
  MAP/finetune/    the work folder: `data/` (the map's photos prepared as `prepare colmap`
                   does: `train/` leave-one-out without the held-back photos, `val/` the
                   held-back ones as queries) and `run/` (the training run: config.yaml,
                   metrics.jsonl, checkpoints). Running the command again continues the
                   run with a new budget (`--restart` starts over).
  MAP/finetuned/   the result when it beats the start on validation: parameters and
                   model.yaml as `save_params` writes them, `extra.json` naming the map
                   file's sha256 (the key: weights of another map are never used), the
                   start weights, the steps and the validation AUC before and after.
`localize --map MAP` uses MAP/finetuned when it is present and keyed to MAP/map.npz, and
the `--checkpoint` given otherwise (an explicit `--checkpoint` wins).

The training recipe is the named preset `PRESETS["default"]` (the shipped weights'
real-scene recipe at a lower, constant learning rate); `--preset` picks another.
"""
from __future__ import annotations

import dataclasses
import pathlib
import shutil
import time
from typing import Optional

import pycolmap

from a2gnn_jax import config as config_lib
from a2gnn_jax import outputs, prepare, training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.convert import load_any_checkpoint
from a2gnn_jax.experiment import DataConfig, ExperimentConfig, TrainConfig
from a2gnn_jax.map import mapfile
from a2gnn_jax.map.map_weights import WEIGHTS_DIR, map_digest

TOOL = "map finetune"
WORK_DIR = "finetune"
SCENE = "map"
# Photos a map needs to be fine-tuned on: at least 2 held back for validation and 4 to
# train on (each query needs co-visible photos of its own).
MIN_IMAGES = 6
KEY_FILE = "map_sha256.txt"     # the map file the work folder's run belongs to
WORK_LAYOUT = outputs.Layout(entries={"data": outputs.ANY, "run": outputs.ANY,
                                      KEY_FILE: outputs.FILE}, required=())

# Training presets, by name (the run's config is saved in MAP/finetune/run/config.yaml).
# "default": the real-scene recipe of the shipped weights (configs/real_a2gnn.yaml):
# 4 samples a step, 16-256 points a side, each side's outlier rate 0.5-0.9, colour
# jitter, two thirds of the samples the query's best co-visible photo and a third one
# drawn from its ten best; a constant learning rate of 1e-4 after 20 warm-up steps
# (a tenth of the recipe's peak: the start is already trained), validation every 40 steps.
PRESETS = {
    "default": dict(
        data=dict(topk=1, npts=[100, 256], outlier_rate=[0.5, 0.9], val_npts=[10, 1024],
                  val_outlier_rate=[0.0, 1.0], inls2d_thres=0.001,
                  color_jitter=dict(probability=0.75, brightness=0.35, contrast=0.2,
                                    gamma=0.2, channel_gain=0.05, noise=0.03),
                  buckets=[256], val_buckets=[256, 512, 1024]),
        sources=[dict(weight=2.0), dict(weight=1.0, topk=1, random_topk=True)],
        train=dict(batch_size=4, lr=1.0e-4, lr_schedule="constant", warmup_steps=20,
                   clip_grad_norm=5.0, rpthres=0.01, log_every=10, eval_every=40,
                   best_metric="val_auc_5px", best_mode="max",
                   validation_ransac=dict(method="colmap", iterations=10000,
                                          confidence=0.9999)),
    ),
}
# "anchored": "default" with each step also pulling the weights back toward the start
# (L2-SP, train.anchor_weight: w -= lr * 100 * (w - w_start)), which bounds how far a
# few photos can move them from the generalist.
PRESETS["anchored"] = dict(PRESETS["default"],
                           train=dict(PRESETS["default"]["train"], anchor_weight=100.0))
STEP_CAP = 1_000_000   # train.steps of a budgeted run: the budget ends it first


class FinetuneError(ValueError):
    """A map that cannot be fine-tuned (the message says why and what to do)."""


@dataclasses.dataclass(frozen=True)
class FinetuneOptions:
    """How `main` fine-tunes.

    Attributes:
      minutes: wall-clock budget of the training (data preparation and the export
        come on top: seconds for maps of tens of photos).
      val_every: every n-th photo by name is a validation query.
      patience: stop after this many validations in a row without a better AUC.
      preset: a key of PRESETS.
      seed: the run's seed (sampling, augmentation).
      restart: discard an earlier run in MAP/finetune instead of continuing it.
    """

    minutes: float = 10.0
    val_every: int = 5
    patience: int = 6
    preset: str = "default"
    seed: int = 0
    restart: bool = False

    def __post_init__(self):
        if not (self.minutes > 0 and self.minutes < 1e6):
            raise FinetuneError(f"--minutes {self.minutes}: expected a positive budget")
        if self.val_every < 2:
            raise FinetuneError(f"--val-every {self.val_every}: expected 2 or more (every "
                                "n-th photo is held back for validation)")
        if self.patience < 1:
            raise FinetuneError(f"--patience {self.patience}: expected 1 or more")
        if self.preset not in PRESETS:
            raise FinetuneError(f"--preset {self.preset!r}: expected one of "
                                f"{', '.join(sorted(PRESETS))}")


@dataclasses.dataclass
class FinetuneResult:
    """What `main` did: the validation AUC@5px of the start and of the best step, the
    steps run, why it stopped, and the weights folder written (None when the start
    stayed best)."""

    start_auc: Optional[float]
    best_auc: Optional[float]
    best_step: Optional[int]
    steps: int
    stopped: str
    weights: Optional[pathlib.Path]
    seconds: float


# ---------------------------------------------------------------------------- the parts
def experiment_config(model_config: ModelConfig, data_root: pathlib.Path, checkpoint: str,
                      options: FinetuneOptions) -> ExperimentConfig:
    """The run's config: PRESETS[options.preset] over the map's prepared photos."""
    preset = PRESETS[options.preset]
    train_sources = [dict(kind="released", root="train", dataset=SCENE, split="train",
                          npts=[16, 256], **source) for source in preset["sources"]]
    # Validation: each held-back photo against its 1st, 2nd and 3rd co-visible photo.
    val_sources = [dict(kind="released", root="val", dataset=SCENE, split="test",
                        retrieval_rank=rank, name=SCENE) for rank in (1, 2, 3)]
    data = dict(preset["data"], root=str(data_root), train=train_sources, val=val_sources)
    train = dict(preset["train"], steps=STEP_CAP, seed=options.seed,
                 init_from=str(checkpoint))
    return ExperimentConfig(
        model=model_config,
        data=config_lib.from_dict(DataConfig, data, where=f"preset {options.preset}:data"),
        train=config_lib.from_dict(TrainConfig, train, where=f"preset {options.preset}:train"))


def check_map(map_dir: pathlib.Path, model_dir: pathlib.Path, val_every: int
              ) -> mapfile.MapFile:
    """The map file, after checking the map can be fine-tuned (FinetuneError else)."""
    if not (map_dir / mapfile.FILE_NAME).is_file():
        raise FinetuneError(f"MAP {map_dir}: no {mapfile.FILE_NAME} (a map folder written by "
                            "`python -m a2gnn_jax.map build` or `export`)")
    map_file = mapfile.read(map_dir / mapfile.FILE_NAME)
    if not model_dir.is_dir():
        raise FinetuneError(f"--model {model_dir}: no such COLMAP model folder (a map from "
                            "`map export` keeps its model where it was: pass --model)")
    count = map_file.num_images
    held_back = len(range(0, count, val_every))
    if count < MIN_IMAGES or count - held_back < MIN_IMAGES - 2:
        raise FinetuneError(
            f"MAP {map_dir}: {count} photos; fine-tuning needs at least {MIN_IMAGES} (with "
            f"--val-every {val_every}: {held_back} held back for validation, at least "
            f"{MIN_IMAGES - 2} to train on); add photos to the map, or use the weights as "
            "they are")
    return map_file


def held_back_names(names, val_every: int) -> list[str]:
    """The validation photos: every `val_every`-th of `names` sorted (positions 0, n, 2n...)."""
    return sorted(names)[::val_every]


def model_without_images(model_dir: pathlib.Path, names: set[str], out: pathlib.Path) -> int:
    """Writes the COLMAP model without the images `names` (their observations removed,
    and the points left seen by fewer than two images); returns its image count."""
    model = pycolmap.Reconstruction(str(model_dir))
    for image_id, image in list(model.images.items()):
        if image.name not in names:
            continue
        for index, point in enumerate(image.points2D):
            if point.has_point3D():
                model.delete_observation(image_id, index)
        model.deregister_frame(image.frame_id)
    for point_id in list(model.point3D_ids()):
        if model.points3D[point_id].track.length() < 2:
            model.delete_point3D(point_id)
    out.mkdir(parents=True, exist_ok=True)
    model.write(str(out))
    return model.num_reg_images()


def _prepare(map_file: mapfile.MapFile, model_dir: pathlib.Path, images: pathlib.Path,
             out: pathlib.Path, split: str, queries: Optional[pathlib.Path]) -> None:
    """`prepare colmap` of the model into `out`, detected as the map's keypoints were."""
    detection = map_file.detection
    argv = ["colmap", "--model", str(model_dir), "--images", str(images),
            "--out", str(out), "--scene", SCENE, "--split", split,
            "--features", str(detection["features"]),
            "--max-keypoints", str(detection["max_keypoints"]),
            "--pixel-convention", str(detection["pixel_convention"])]
    argv += ["--queries", str(queries)] if queries is not None else ["--query-every", "1"]
    if not detection["undistort"]:
        argv.append("--ignore-distortion")
    code = prepare.main(argv)
    if code != 0:
        shutil.rmtree(out, ignore_errors=True)
        raise FinetuneError(f"--images {images}: preparing the map's photos failed (exit "
                            f"{code}; the message above says why)")


def prepare_photos(map_file: mapfile.MapFile, model_dir: pathlib.Path, images: pathlib.Path,
                   data_dir: pathlib.Path, val_every: int) -> None:
    """The map's photos as two datasets (`prepare colmap`), kept when an earlier run
    prepared them: `data_dir/train`, every photo but the held-back ones a query against
    the others, from the model without the held-back photos (so training never sees
    them, not even as database images); `data_dir/val`, the held-back photos as queries
    against the map's other photos."""
    held_back = held_back_names(map_file.image_names, val_every)
    if not (data_dir / "train" / "datasets.yml").is_file():
        model_without_images(model_dir, set(held_back), data_dir / "train_model")
        _prepare(map_file, data_dir / "train_model", images, data_dir / "train", "train", None)
    if not (data_dir / "val" / "datasets.yml").is_file():
        names = data_dir / "val_queries.txt"
        names.write_text("".join(f"{name}\n" for name in held_back))
        _prepare(map_file, model_dir, images, data_dir / "val", "test", names)


def _logged_auc(metrics_path: pathlib.Path, step: Optional[int], name: str
                ) -> Optional[float]:
    from a2gnn_jax.plot import read_metrics
    if step is None or not metrics_path.is_file():
        return None
    values = [row[name] for row in read_metrics(metrics_path)
              if row["step"] == step and isinstance(row.get(name), (int, float))]
    return float(values[-1]) if values else None


def main(map_dir: str | pathlib.Path, images: str | pathlib.Path,
         checkpoint: str | pathlib.Path, options: FinetuneOptions = FinetuneOptions(),
         model_dir: Optional[str | pathlib.Path] = None, progress: bool = True
         ) -> FinetuneResult:
    """Fine-tunes `checkpoint` on the map in `map_dir` (module docstring).

    Args:
      map_dir: the map folder (MAP/map.npz; MAP/sparse/0 unless `model_dir`).
      images: the folder the map's photo names are relative to.
      checkpoint: the weights to start from (our orbax folder or a reference .ckpt).
      model_dir: the map's COLMAP model (default MAP/sparse/0, what `map build` writes).
    Raises:
      FinetuneError: the map cannot be fine-tuned (too few photos, no model, ...).
      outputs.OutputRefused: MAP/finetune is not this tool's work folder.
    """
    started = time.monotonic()
    map_dir, images = pathlib.Path(map_dir), pathlib.Path(images)
    model_dir = pathlib.Path(model_dir) if model_dir is not None else map_dir / "sparse" / "0"
    if not images.is_dir():
        raise FinetuneError(f"--images {images}: no such folder (the map's photos)")
    map_file = check_map(map_dir, model_dir, options.val_every)
    key = map_digest(map_dir / mapfile.FILE_NAME)
    _, model_config = load_any_checkpoint(checkpoint)

    work = outputs.WorkFolder(map_dir / WORK_DIR, TOOL, flag="MAP", layout=WORK_LAYOUT,
                              inputs=[("--images", images), ("--model", model_dir)],
                              overwrite=True)
    work.check()
    # The run belongs to this map file and this split of its photos; another one (the map
    # rebuilt, another --val-every) starts over.
    record, belongs_to = work.path / KEY_FILE, f"{key} val_every={options.val_every}"
    earlier = record.read_text().strip() if record.is_file() else None
    if options.restart or earlier != belongs_to or not work.path.is_dir():
        work.create()          # a fresh work folder (an earlier one of this tool cleared)
    record.write_text(belongs_to + "\n")
    data_dir, run_dir = work.path / "data", work.path / "run"
    prepare_photos(map_file, model_dir, images, data_dir, options.val_every)

    config = experiment_config(model_config, data_dir, str(pathlib.Path(checkpoint).absolute()),
                               options)
    deadline = started + options.minutes * 60.0
    try:
        result = training.train(config, run_dir, progress=progress, deadline=deadline,
                                patience=options.patience, validate_start=True)
    except training.ConfigMismatchError as error:
        raise FinetuneError(f"{work.path} holds a fine-tune of this map with other settings "
                            f"(--preset / --seed): pass --restart to start over, or the "
                            f"earlier settings to continue it ({error})") from None
    metrics_path = run_dir / training.METRICS_FILE
    name = config.train.best_metric
    start_auc = _logged_auc(metrics_path, 0, name)
    weights = None
    # Written only when a step beats the start on validation (ties keep the start).
    improved = (result.best_metric is not None and start_auc is not None
                and result.best_metric > start_auc)
    if improved and result.params_dir is not None:
        params, _, _ = orbax_io.restore_params(result.params_dir)
        weights = orbax_io.save_params(
            map_dir / WEIGHTS_DIR, params, model_config, overwrite=True,
            extra={"map_sha256": key, "start_checkpoint": str(checkpoint),
                   "step": result.best_step, "val_auc_5px_start": start_auc,
                   "val_auc_5px": result.best_metric, "preset": options.preset,
                   "val_every": options.val_every, "seed": options.seed})
    return FinetuneResult(start_auc=start_auc, best_auc=result.best_metric,
                          best_step=result.best_step, steps=result.step,
                          stopped=result.stopped, weights=weights,
                          seconds=time.monotonic() - started)
