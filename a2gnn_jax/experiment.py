"""Experiment configuration: model + data + training, one frozen dataclass per section.

An experiment YAML (`configs/a2gnn_megadepth.yaml`, `configs/synthetic_quick.yaml`, ...)
has the sections `model`, `data`, `train`. `model` is either the name of a model config
in `configs/` (`a2gnn`, `gomatch`) or a mapping of `ModelConfig` fields; a mapping with
a `base` key starts from that named config and overrides the rest.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Optional, Sequence

from a2gnn_jax import config as config_lib
from a2gnn_jax.config import ConfigError, ModelConfig
from a2gnn_jax.data.augment import ColorJitter
from a2gnn_jax.data.synthetic import SyntheticConfig
from a2gnn_jax.pose import PROTOCOL_RANSAC, RansacSettings

CONFIG_DIR = pathlib.Path(__file__).resolve().parents[1] / "configs"


@dataclasses.dataclass(frozen=True)
class SourceConfig:
    """One data source. kind: "synthetic" or "released" (GoMatch layout, ours too)."""

    kind: str = "synthetic"
    weight: float = 1.0             # sampling weight when several sources are mixed
    num_samples: int = 1024         # synthetic: samples per epoch
    seed: int = 0                   # synthetic: scene seed (train and val must differ)
    scene: SyntheticConfig = SyntheticConfig()   # synthetic: scene generator settings
    cache_scenes: int = 256         # synthetic: scenes kept in memory (about 1.3 MB each)
    root: str = ""                  # released: data root (relative: to data.root)
    dataset: str = ""               # released: entry name in datasets.yml
    datasets_yml: str = ""          # released: default <root>/datasets.yml (relative: to the
                                    # current directory)
    split: str = "train"            # released: split of that entry
    keypoints: str = "SIFT1024"     # released: keypoint cache (SIFT1024, SuperPoint_r4)
    query_names: tuple[str, ...] = ()   # released: keep only these queries (empty = all)
    exclude_names: tuple[str, ...] = ()  # released: drop these queries
    only_query_every: int = 0       # released: keep only the queries `--query-every N` picks
    exclude_query_every: int = 0    # released: drop them (held-out evaluation images)
    # Per-source sampling, overriding data.topk / data.random_topk / data.outlier_rate /
    # data.npts (training) for this source only: e.g. a share of samples whose 3D side is
    # one database image drawn from the query's top 10 at a higher outlier rate, as the
    # weaker retrievals of top-k evaluation bring; or a lower minimum of points for
    # sparse real maps, where most queries have fewer than 50 ground-truth inliers.
    topk: int = 0                   # 0: data.topk
    random_topk: Optional[bool] = None   # None: data.random_topk
    outlier_rate: tuple[float, ...] = ()  # (): data.outlier_rate (training only)
    npts: tuple[int, ...] = ()      # (): data.npts (training only), else [min, max]
    # released: r matches each query against its retrieval list from the r-th image on
    # (with topk 1: that image alone); 1 = the list as retrieved. Validation uses ranks
    # 2 and 3 for more (query, image) pairs from scenes of ten photos.
    retrieval_rank: int = 1
    # The validation scene this source's samples are scored under (default its dataset;
    # sources sharing a name pool into one scene of the per-scene mean).
    name: str = ""

    def __post_init__(self):
        if self.kind not in ("synthetic", "released"):
            raise ConfigError(f"data source kind={self.kind!r}: expected synthetic or released")
        if self.kind == "released" and not (self.root and self.dataset):
            raise ConfigError("data source kind=released needs root and dataset")
        if not self.weight > 0:
            raise ConfigError(f"data source weight={self.weight!r}: expected > 0")
        if self.cache_scenes < 1:
            raise ConfigError(f"data source cache_scenes={self.cache_scenes!r}: expected >= 1")
        if self.retrieval_rank < 1:
            raise ConfigError(f"data source retrieval_rank={self.retrieval_rank!r}: expected "
                              ">= 1")
        if self.retrieval_rank > 1 and (self.kind != "released" or self.random_topk):
            raise ConfigError(f"data source retrieval_rank={self.retrieval_rank!r} is built for "
                              "released sources without random_topk only")
        for name in ("only_query_every", "exclude_query_every", "topk"):
            if getattr(self, name) < 0:
                raise ConfigError(f"data source {name}={getattr(self, name)!r}: expected >= 0")
        if self.outlier_rate and not (len(self.outlier_rate) == 2
                                      and 0 <= self.outlier_rate[0] <= self.outlier_rate[1] <= 1):
            raise ConfigError(f"data source outlier_rate={list(self.outlier_rate)!r}: expected "
                              "[min, max] with 0 <= min <= max <= 1, or empty")
        if self.npts and not (len(self.npts) == 2 and 1 <= self.npts[0] <= self.npts[1]):
            raise ConfigError(f"data source npts={list(self.npts)!r}: expected [min, max] with "
                              "1 <= min <= max, or empty")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    # Base of the released sources' relative roots (relative: to the current directory):
    # --set data.root=DIR moves them all, --set data.train.0.root=DIR one source.
    root: str = ""
    train: tuple[SourceConfig, ...] = (SourceConfig(),)
    val: tuple[SourceConfig, ...] = (SourceConfig(num_samples=64, seed=1),)
    topk: int = 1
    npts: tuple[int, int] = (100, 1024)             # training point bounds per side
    outlier_rate: tuple[float, float] = (0.5, 0.5)  # training outlier-rate range
    val_npts: tuple[int, int] = (10, 1024)
    val_outlier_rate: tuple[float, float] = (0.0, 1.0)
    inls2d_thres: float = 0.001
    random_topk: bool = False
    # Training only: per-sample changes of the query photo's colours (data/augment.py).
    color_jitter: ColorJitter = ColorJitter()
    # Training only: each sample's query camera rolls by up to this many degrees about
    # its optical axis (data/query_roll.py; 0: off).
    query_roll_deg: float = 0.0
    # Pad sizes; every (N bucket, M bucket) pair compiles the train step once, so keep
    # the training buckets few. Validation samples (all keypoints) use val_buckets.
    buckets: tuple[int, ...] = (1024,)
    val_buckets: tuple[int, ...] = (256, 512, 1024)
    train_samples: int = 0          # samples per epoch of a mix of sources (0: their total)
    prefetch: int = 2


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000               # total steps; re-running with a larger value continues
    batch_size: int = 16
    microbatches: int = 1           # chunks per batch run in sequence (same step, less memory)
    optimizer: str = "adam"         # "adam" (the reference) or "sgd" (plain gradient steps:
                                    # runs that differ by round-off stay round-off apart)
    lr: float = 1e-3                # peak learning rate
    lr_schedule: str = "constant"   # "constant" (the reference) or "warmup_cosine"
    warmup_steps: int = 0           # linear warm-up from 0 to lr (both schedules)
    decay_steps: int = 0            # warmup_cosine: steps from 0 to the end of the decay
    final_lr_fraction: float = 0.0  # warmup_cosine: lr after the decay, as a fraction of lr
    clip_grad_norm: float = 0.0     # > 0: clip the gradient to this global norm before Adam
    ema_decay: float = 0.0          # > 0: validate and ship a moving average of the weights
    # > 0: each step also pulls the weights back toward those the run started from
    # (init_from, or the fresh ones), decoupled from Adam as AdamW decays toward zero:
    # w -= lr * anchor_weight * (w - w_start) (L2-SP; `training.pull_toward_start`).
    anchor_weight: float = 0.0
    seed: int = 93                  # the reference's default seed
    rpthres: float = 0.01           # classifier label threshold (normalised reprojection)
    val_batch_size: int = 0         # 0: batch_size
    log_every: int = 10
    eval_every: int = 200           # validation, then a checkpoint ranked by best_metric
    keep_checkpoints: int = 1       # best checkpoints kept besides the latest
    best_metric: str = "val_loss"   # a validation key of metrics.jsonl ranking checkpoints
    best_mode: str = "min"          # "min" (losses, errors) or "max" (val_auc_*px)
    init_from: str = ""             # fine-tune from our orbax dir or a reference .ckpt
    distributed: bool = False       # call jax.distributed.initialize() (multi-host)
    pose_threads: int = 2           # host threads solving PnP during validation
    # The PnP-RANSAC of validation's pose estimates (pose.RansacSettings; default the
    # reference's protocol, AP3P with 1000 iterations).
    validation_ransac: RansacSettings = PROTOCOL_RANSAC
    # Test-time query rolls of validation's matching, as evaluate.py's --query-rolls
    # (one pass per angle, the accepted pairs united; losses from the plain pass), so
    # checkpoints are ranked as they will be used; () one plain pass.
    validation_query_rolls: tuple[float, ...] = ()
    # Test-time query pruning of validation's matching, as evaluate.py's --prune-query
    # (each pass followed by one on the K most matchable query keypoints); 0 off.
    validation_prune_query: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size", "microbatches", "log_every", "eval_every",
                     "keep_checkpoints", "pose_threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name}={getattr(self, name)!r}: expected >= 1")
        if self.val_batch_size < 0:
            raise ConfigError(f"train.val_batch_size={self.val_batch_size!r}: expected >= 0")
        if not self.lr > 0:
            raise ConfigError(f"train.lr={self.lr!r}: expected > 0")
        if self.optimizer not in ("adam", "sgd"):
            raise ConfigError(f"train.optimizer={self.optimizer!r}: expected 'adam' or 'sgd'")
        if self.lr_schedule not in ("constant", "warmup_cosine"):
            raise ConfigError(f"train.lr_schedule={self.lr_schedule!r}: expected 'constant' or "
                              "'warmup_cosine'")
        for name in ("warmup_steps", "decay_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name}={getattr(self, name)!r}: expected >= 0")
        if self.lr_schedule == "warmup_cosine" and not self.decay_steps > self.warmup_steps:
            raise ConfigError(f"train.decay_steps={self.decay_steps!r} must exceed "
                              f"train.warmup_steps={self.warmup_steps!r} for warmup_cosine")
        if not 0 <= self.final_lr_fraction <= 1:
            raise ConfigError(f"train.final_lr_fraction={self.final_lr_fraction!r}: expected "
                              "0..1")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"train.ema_decay={self.ema_decay!r}: expected 0 <= ema_decay < 1")
        if not self.clip_grad_norm >= 0:
            raise ConfigError(f"train.clip_grad_norm={self.clip_grad_norm!r}: expected >= 0")
        if not self.anchor_weight >= 0:
            raise ConfigError(f"train.anchor_weight={self.anchor_weight!r}: expected >= 0")
        if self.best_mode not in ("min", "max"):
            raise ConfigError(f"train.best_mode={self.best_mode!r}: expected 'min' or 'max'")
        from a2gnn_jax.evaluation.matchers import check_query_rolls   # deferred: JAX
        try:
            check_query_rolls(self.validation_query_rolls)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"train.validation_query_rolls={list(self.validation_query_rolls)!r}: "
                              "expected distinct finite angles in degrees") from error
        from a2gnn_jax.pruning import check_keep   # deferred: JAX
        try:
            check_keep(self.validation_prune_query)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"train.validation_prune_query={self.validation_prune_query!r}: "
                              f"{error}") from error
        if not self.best_metric.startswith("val_"):
            raise ConfigError(f"train.best_metric={self.best_metric!r}: expected a validation "
                              "metric (val_loss, val_auc_5px, ...)")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()


DEFAULT_MODEL = "a2gnn"   # the model of an experiment config without a model section


def resolve_model_section(section, where: str) -> ModelConfig:
    """`model:` as a name (`a2gnn`), a mapping, or a mapping with `base: <name>`."""
    if isinstance(section, str):
        section = {"base": section}
    section = dict(section or {})
    base = section.pop("base", None)
    fields = {}
    if base is not None:
        path = CONFIG_DIR / f"{base}.yaml"
        if not path.exists():
            raise ConfigError(f"{where}: model base {base!r}: no such config {path.name}")
        fields = config_lib.load_yaml(path)
    fields.update(section)
    return config_lib.from_dict(ModelConfig, fields, where=f"{where}:model")


def load_experiment(path: str | pathlib.Path, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Reads an experiment YAML and applies `--set` style dotted overrides.

    A model named by its base config (`model: a2gnn`) takes field overrides as if it were
    written `model: {base: a2gnn}`: `--set model.compute_dtype=bfloat16`.
    """
    data = config_lib.load_yaml(path)
    data.setdefault("model", DEFAULT_MODEL)
    for item in overrides:
        if item.strip().startswith("model.") and isinstance(data["model"], str):
            data["model"] = {"base": data["model"]}
        config_lib.apply_override(data, item)
    unknown = sorted(set(data) - {"model", "data", "train"})
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {unknown}; expected model, data, train")
    return ExperimentConfig(
        model=resolve_model_section(data["model"], str(path)),
        data=config_lib.from_dict(DataConfig, data.get("data"), where=f"{path}:data"),
        train=config_lib.from_dict(TrainConfig, data.get("train"), where=f"{path}:train"),
    )
