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
from a2gnn_jax.config import ConfigError, ModelConfig, check_settings, setting
from a2gnn_jax.data.augment import ColorJitter
from a2gnn_jax.data.synthetic import SyntheticConfig
from a2gnn_jax.inference.recipe import (RECIPES, InferenceRecipe, check_prune_query,
                                        check_query_rolls, get_recipe)
from a2gnn_jax.inference.pose import PROTOCOL_RANSAC, RansacSettings

CONFIG_DIR = pathlib.Path(__file__).resolve().parents[1] / "configs"


# The seeds numpy's generators take.
SEED_RANGE = dict(low=0, high=2**32 - 1)


@dataclasses.dataclass(frozen=True)
class SourceConfig:
    """One data source. kind: "synthetic" or "released" (GoMatch layout, ours too)."""

    kind: str = setting("synthetic", choices=("synthetic", "released"))
    weight: float = setting(1.0, above=0)   # sampling weight when several sources are mixed
    num_samples: int = setting(1024, low=1)   # synthetic: samples per epoch
    seed: int = setting(0, **SEED_RANGE)      # synthetic: scene seed (train and val must differ)
    scene: SyntheticConfig = SyntheticConfig()   # synthetic: scene generator settings
    cache_scenes: int = setting(256, low=1)   # synthetic: scenes kept in memory (about 1.3 MB each)
    root: str = setting("")                 # released: data root (relative: to data.root)
    dataset: str = setting("")              # released: entry name in datasets.yml
    datasets_yml: str = setting("")         # released: default <root>/datasets.yml (relative:
                                            # to the current directory)
    split: str = setting("train")           # released: split of that entry
    keypoints: str = setting("SIFT1024")    # released: keypoint cache (SIFT1024, SuperPoint_r4)
    query_names: tuple[str, ...] = setting(())   # released: keep only these queries (empty = all)
    exclude_names: tuple[str, ...] = setting(())  # released: drop these queries
    # released: keep only the queries `--query-every N` picks / drop them (held-out
    # evaluation images); 0 off.
    only_query_every: int = setting(0, low=0)
    exclude_query_every: int = setting(0, low=0)
    # Per-source sampling, overriding data.topk / data.random_topk / data.outlier_rate /
    # data.npts (training) for this source only: e.g. a share of samples whose 3D side is
    # one database image drawn from the query's top 10 at a higher outlier rate, as the
    # weaker retrievals of top-k evaluation bring; or a lower minimum of points for
    # sparse real maps, where most queries have fewer than 50 ground-truth inliers.
    topk: int = setting(0, low=0)           # 0: data.topk
    random_topk: Optional[bool] = setting(None)   # None: data.random_topk
    # (): data.outlier_rate (training only), else [min, max]
    outlier_rate: tuple[float, ...] = setting((), length=2, empty_ok=True, ordered=True,
                                              low=0, high=1)
    # (): data.npts (training only), else [min, max]
    npts: tuple[int, ...] = setting((), length=2, empty_ok=True, ordered=True, low=1)
    # released: r matches each query against its retrieval list from the r-th image on
    # (with topk 1: that image alone); 1 = the list as retrieved. Validation uses ranks
    # 2 and 3 for more (query, image) pairs from scenes of ten photos.
    retrieval_rank: int = setting(1, low=1)
    # The validation scene this source's samples are scored under (default its dataset;
    # sources sharing a name pool into one scene of the per-scene mean).
    name: str = setting("")

    def __post_init__(self):
        check_settings(self, "source")
        if self.kind == "released" and not (self.root and self.dataset):
            raise ConfigError("data source kind=released needs root and dataset")
        if self.retrieval_rank > 1 and (self.kind != "released" or self.random_topk):
            raise ConfigError(f"data source retrieval_rank={self.retrieval_rank!r} is built for "
                              "released sources without random_topk only")


# [min, max] points per side, and the pad sizes.
NPTS_RANGE = dict(ordered=True, low=1)
RATE_RANGE = dict(ordered=True, low=0, high=1)
BUCKETS_RANGE = dict(min_length=1, low=1)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    # Base of the released sources' relative roots (relative: to the current directory):
    # --set data.root=DIR moves them all, --set data.train.0.root=DIR one source.
    root: str = setting("")
    train: tuple[SourceConfig, ...] = setting((SourceConfig(),), min_length=1)
    val: tuple[SourceConfig, ...] = setting((SourceConfig(num_samples=64, seed=1),),
                                            min_length=1)
    topk: int = setting(1, low=1)
    npts: tuple[int, int] = setting((100, 1024), **NPTS_RANGE)   # training points per side
    outlier_rate: tuple[float, float] = setting((0.5, 0.5), **RATE_RANGE)  # training range
    val_npts: tuple[int, int] = setting((10, 1024), **NPTS_RANGE)
    val_outlier_rate: tuple[float, float] = setting((0.0, 1.0), **RATE_RANGE)
    inls2d_thres: float = setting(0.001, above=0)
    random_topk: bool = setting(False)
    # Training only: per-sample changes of the query photo's colours (data/augment.py).
    color_jitter: ColorJitter = ColorJitter()
    # Training only: each sample's query camera rolls by up to this many degrees about
    # its optical axis (data/query_roll.py; 0: off).
    query_roll_deg: float = setting(0.0, low=0, high=180)
    # Pad sizes; every (N bucket, M bucket) pair compiles the train step once, so keep
    # the training buckets few. Validation samples (all keypoints) use val_buckets. The
    # largest must hold npts / val_npts's maximum (samples are cut to it), the smallest
    # the model's kNN graph (`ExperimentConfig`).
    buckets: tuple[int, ...] = setting((1024,), **BUCKETS_RANGE)
    val_buckets: tuple[int, ...] = setting((256, 512, 1024), **BUCKETS_RANGE)
    # Samples per epoch of a mix of sources (0: their total).
    train_samples: int = setting(0, low=0)
    prefetch: int = setting(2, low=0)

    def __post_init__(self):
        check_settings(self, "data")
        pads = [("data.buckets", self.buckets, "data.npts", self.npts)]
        pads += [("data.buckets", self.buckets, f"data.train.{index}.npts", source.npts)
                 for index, source in enumerate(self.train) if source.npts]
        pads.append(("data.val_buckets", self.val_buckets, "data.val_npts", self.val_npts))
        for bucket_key, buckets, npts_key, npts in pads:
            if max(buckets) < npts[1]:
                raise ConfigError(
                    f"{bucket_key}={list(buckets)}: the largest pad size {max(buckets)} is below "
                    f"{npts_key}[1]={npts[1]}, the most points a sample may have per side (it "
                    "would stop the run when such a sample comes)")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    # Total steps; re-running with a larger value continues.
    steps: int = setting(1000, low=1)
    batch_size: int = setting(16, low=1)
    # Chunks per batch run in sequence (same step, less memory).
    microbatches: int = setting(1, low=1)
    # "adam" (the reference) or "sgd" (plain gradient steps: runs that differ by round-off
    # stay round-off apart).
    optimizer: str = setting("adam", choices=("adam", "sgd"))
    lr: float = setting(1e-3, above=0)     # peak learning rate
    # "constant" (the reference) or "warmup_cosine".
    lr_schedule: str = setting("constant", choices=("constant", "warmup_cosine"))
    warmup_steps: int = setting(0, low=0)   # linear warm-up from 0 to lr (both schedules)
    decay_steps: int = setting(0, low=0)    # warmup_cosine: steps from 0 to the end of the decay
    # warmup_cosine: lr after the decay, as a fraction of lr.
    final_lr_fraction: float = setting(0.0, low=0, high=1)
    # > 0: clip the gradient to this global norm before Adam.
    clip_grad_norm: float = setting(0.0, low=0)
    # > 0: validate and ship a moving average of the weights.
    ema_decay: float = setting(0.0, low=0, below=1)
    # > 0: each step also pulls the weights back toward those the run started from
    # (init_from, or the fresh ones), decoupled from Adam as AdamW decays toward zero:
    # w -= lr * anchor_weight * (w - w_start) (L2-SP; `training.pull_toward_start`).
    anchor_weight: float = setting(0.0, low=0)
    seed: int = setting(93, **SEED_RANGE)   # the reference's default seed
    # Classifier label threshold (normalised reprojection error): a pair below it is a
    # positive, so at 0 or below no pair is.
    rpthres: float = setting(0.01, above=0)
    val_batch_size: int = setting(0, low=0)   # 0: batch_size
    log_every: int = setting(10, low=1)
    eval_every: int = setting(200, low=1)   # validation, then a checkpoint ranked by best_metric
    keep_checkpoints: int = setting(1, low=1)   # best checkpoints kept besides the latest
    # A validation key of metrics.jsonl ranking checkpoints.
    best_metric: str = setting("val_loss")
    best_mode: str = setting("min", choices=("min", "max"))   # "max" for val_auc_*px
    init_from: str = setting("")    # fine-tune from our orbax dir or a reference .ckpt
    distributed: bool = setting(False)   # call jax.distributed.initialize() (multi-host)
    pose_threads: int = setting(2, low=1)   # host threads solving PnP during validation
    # The inference recipe validation solves its poses with (`inference.recipe.RECIPES`;
    # `validation_inference()`): its PnP-RANSAC, query rolls and pruning, top-1 (each
    # validation sample is one database image), RANSAC's pose unrefined. Default the
    # papers' protocol, AP3P with 1000 iterations. The three fields below override it.
    validation_recipe: str = setting("reference", choices=tuple(sorted(RECIPES)))
    # The PnP-RANSAC of validation's pose estimates (pose.RansacSettings), when it is
    # not the protocol's: replaces the recipe's solver, trials, threshold and seed.
    validation_ransac: RansacSettings = PROTOCOL_RANSAC
    # Test-time query rolls of validation's matching, as evaluate.py's --query-rolls
    # (one pass per angle, the accepted pairs united; losses from the plain pass), so
    # checkpoints are ranked as they will be used; () the recipe's.
    validation_query_rolls: tuple[float, ...] = setting(())
    # Test-time query pruning of validation's matching, as evaluate.py's --prune-query
    # (each pass followed by one on the K most matchable query keypoints); 0 the recipe's.
    validation_prune_query: int = setting(0, low=0)

    def __post_init__(self):
        check_settings(self, "train")
        if self.lr_schedule == "warmup_cosine" and not self.decay_steps > self.warmup_steps:
            raise ConfigError(f"train.decay_steps={self.decay_steps!r} must exceed "
                              f"train.warmup_steps={self.warmup_steps!r} for warmup_cosine")
        if not self.lr * self.anchor_weight < 2:
            # The pull alone multiplies w - w_start by 1 - lr * anchor_weight a step.
            raise ConfigError(f"train.anchor_weight={self.anchor_weight!r}: with train.lr="
                              f"{self.lr!r} the pull toward the start overshoots and grows "
                              "every step; expected lr * anchor_weight < 2")
        try:
            check_query_rolls(self.validation_query_rolls)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"train.validation_query_rolls={list(self.validation_query_rolls)!r}: "
                              "expected distinct finite angles in degrees within [-180, 180]"
                              ) from error
        try:
            check_prune_query(self.validation_prune_query)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"train.validation_prune_query={self.validation_prune_query!r}: "
                              f"{error}") from error
        self.validation_inference()     # a combination the recipe refuses is refused here
        if not self.best_metric.startswith("val_"):
            raise ConfigError(f"train.best_metric={self.best_metric!r}: expected a validation "
                              "metric (val_loss, val_auc_5px, ...)")

    def validation_inference(self) -> InferenceRecipe:
        """The recipe validation solves with: `validation_recipe` at top-1 (merge
        "after": one database image per sample), unrefined (checkpoints are ranked on
        the network's matches), its solver replaced by `validation_ransac` when that is
        not the protocol's, its rolls / pruning by the validation_* fields when set."""
        changes: dict = dict(topk=1, merge="after", refine_pose=False)
        ransac = self.validation_ransac
        if ransac != PROTOCOL_RANSAC:
            changes.update(pose_solver=ransac.method, ransac_iterations=ransac.iterations,
                           ransac_threshold=ransac.threshold, ransac_seed=ransac.seed)
        if self.validation_query_rolls:
            changes["query_rolls"] = tuple(self.validation_query_rolls)
        if self.validation_prune_query:
            changes["prune_query"] = self.validation_prune_query
        try:
            recipe = get_recipe(self.validation_recipe, **changes)
        except ValueError as error:
            raise ConfigError(f"train.validation_recipe={self.validation_recipe!r}: {error}") \
                from None
        if ransac != PROTOCOL_RANSAC and recipe.ransac().confidence != ransac.confidence:
            raise ConfigError(f"train.validation_ransac.confidence={ransac.confidence!r}: a "
                              f"recipe's {ransac.method} solver stops at confidence "
                              f"{recipe.ransac().confidence}; expected that")
        return recipe


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()

    def __post_init__(self):
        k = self.model.num_neighbors
        for key in ("buckets", "val_buckets"):
            smallest = min(getattr(self.data, key))
            if smallest < k:
                raise ConfigError(
                    f"data.{key}={list(getattr(self.data, key))}: the pad size {smallest} is "
                    f"below model.num_neighbors={k}; the kNN graph takes k neighbours among a "
                    "sample's pad slots")


DEFAULT_MODEL = "a2gnn"   # the model of an experiment config without a model section


def resolve_model_section(section, where: str) -> ModelConfig:
    """`model:` as a name (`a2gnn`), a mapping, or a mapping with `base: <name>`.

    A mapping without a base names every architecture field, as a model YAML does
    (`config.model_config_from_dict`)."""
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
    return config_lib.model_config_from_dict(fields, where=f"{where}:model")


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
    sections = dict(
        model=resolve_model_section(data["model"], str(path)),
        data=config_lib.from_dict(DataConfig, data.get("data"), where=f"{path}:data"),
        train=config_lib.from_dict(TrainConfig, data.get("train"), where=f"{path}:train"))
    try:
        return ExperimentConfig(**sections)
    except ConfigError as error:   # what ties the sections together
        raise ConfigError(f"{path}: {error}") from error
