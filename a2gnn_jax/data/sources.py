"""The sample sources the training loader draws from.

A source has `__len__` and `get(index, rng) -> Sample` (what `batching.SampleLoader`
needs). Two kinds and their mix:

* `ReleasedSource`: the (scene, query) items of scenes in the released GoMatch layout,
  each turned into a sample by `samples.build_sample` (the reference loader's steps);
  `StoredReleasedSource` the same read lazily from a `scene_store.SceneStore` (what
  experiments use: memory independent of the number of scenes).
* `synthetic.SyntheticSource` (data/synthetic.py): procedurally generated scenes.
* `MixedSource`: several sources drawn with fixed weights (training). Which source and
  which of its items index `i` stands for is a function of (seed, i) alone, so a resumed
  run and an uninterrupted one see the same samples.
* `ConcatSource`: every item of several sources once (evaluation sets).

`build_source(source_configs, data_config, mode, seed)` builds the source of an
experiment's `data.train` / `data.val` list (training samples through
`augment.ColorJitterSource` when `data.color_jitter` is on, `query_roll.QueryRollSource`
when `data.query_roll_deg` is).
"""
from __future__ import annotations

import pathlib
from typing import Optional, Sequence

import numpy as np

from a2gnn_jax.config import ConfigError
from a2gnn_jax.data import gomatch_format, scene_store
from a2gnn_jax.data.augment import ColorJitterSource
from a2gnn_jax.data.query_roll import QueryRollSource
from a2gnn_jax.data.records import Sample, Scene
from a2gnn_jax.data.samples import build_sample, from_retrieval_rank

MODES = ("train", "eval")


def queries_every_nth(scene: Scene, every: int) -> set:
    """Ids of the images `prepare colmap --query-every N` makes queries.

    That rule takes positions 0, N, 2N, ... of the registered images sorted by name;
    here the scene's images stand for the registered ones (equal unless preparation
    skipped an image whose file was missing).
    """
    by_name = sorted(scene.images.values(), key=lambda record: record.name)
    return {record.image_id for record in by_name[::every]}


def _name_matches(record_name: str, names: set) -> bool:
    """A query name given in a config matches the full stored name or its file name."""
    return record_name in names or pathlib.PurePosixPath(record_name).name in names


def select_queries(scene: Scene, query_names: Sequence[str] = (),
                   exclude_names: Sequence[str] = (), only_query_every: int = 0,
                   exclude_query_every: int = 0) -> list:
    """The scene's query ids, in query order, after the name / every-N filters.

    Args:
      query_names: keep only these (full stored names or file names); empty = all.
      exclude_names: drop these.
      only_query_every: > 0: keep only the queries `--query-every N` would choose.
      exclude_query_every: > 0: drop the queries `--query-every N` would choose (the
        held-out evaluation images stay out of training).
    """
    keep, drop = set(query_names), set(exclude_names)
    only = queries_every_nth(scene, only_query_every) if only_query_every > 0 else None
    held_out = queries_every_nth(scene, exclude_query_every) if exclude_query_every > 0 else set()
    chosen = []
    for query_id in scene.query_ids:
        name = scene.images[query_id].name
        if keep and not _name_matches(name, keep):
            continue
        if drop and _name_matches(name, drop):
            continue
        if only is not None and query_id not in only:
            continue
        if query_id in held_out:
            continue
        chosen.append(query_id)
    return chosen


class ReleasedSource:
    """The (scene, query) items of released-format scenes, as samples.

    Args:
      scenes: the scenes (e.g. `gomatch_format.load_scenes`).
      mode: "train" (outlier-rate control, shuffled orders) or "eval" (all points).
      topk, npts, outlier_rate, inls2d_thres, random_topk: `build_sample` settings.
      retrieval_rank: match each query from its retrieval list's `retrieval_rank`-th image
        on (`samples.from_retrieval_rank`; 1 = as retrieved).
      queries: scene name -> query ids to use; default every scene's `query_ids`.
    """

    def __init__(self, scenes: Sequence[Scene], mode: str, *, topk: int = 1,
                 npts: Sequence[int] = (100, 1024),
                 outlier_rate: Sequence[float] = (0.5, 0.5), inls2d_thres: float = 0.001,
                 random_topk: bool = False, queries: Optional[dict] = None,
                 retrieval_rank: int = 1):
        if mode not in MODES:
            raise ConfigError(f"ReleasedSource: mode={mode!r}: expected one of {MODES}")
        self.scenes = list(scenes)
        self.mode = mode
        self.topk = int(topk)
        self.npts = tuple(int(n) for n in npts)
        self.outlier_rate = tuple(float(r) for r in outlier_rate)
        self.inls2d_thres = float(inls2d_thres)
        self.random_topk = bool(random_topk)
        self.retrieval_rank = int(retrieval_rank)
        self.items: list[tuple[int, object]] = []
        for scene_index, scene in enumerate(self.scenes):
            ids = scene.query_ids if queries is None else queries.get(scene.name, [])
            self.items.extend((scene_index, query_id) for query_id in ids)

    def __len__(self) -> int:
        return len(self.items)

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        if not 0 <= index < len(self.items):
            raise IndexError(f"ReleasedSource: index {index} outside 0..{len(self.items) - 1}")
        scene_index, query_id = self.items[index]
        rng = np.random.default_rng(index) if rng is None else rng
        scene = from_retrieval_rank(self.query_scene(scene_index, query_id), query_id,
                                    self.retrieval_rank)
        return build_sample(scene, query_id, topk=self.topk,
                            merge="before",
                            npts=self.npts, outlier_rate=self.outlier_rate,
                            inls2d_thres=self.inls2d_thres, rng=rng,
                            random_topk=self.random_topk)


    def query_scene(self, scene_index: int, query_id) -> Scene:
        """The scene a query's sample is built from."""
        return self.scenes[scene_index]


class StoredReleasedSource(ReleasedSource):
    """`ReleasedSource` over a `scene_store.SceneStore`: the same samples, each built from
    its query's part of the scene, read when asked for (memory independent of the
    number of scenes). Arguments as `ReleasedSource`, `store` instead of `scenes`."""

    def __init__(self, store, mode: str, **kwargs):
        super().__init__(store.scenes, mode, **kwargs)
        self.store = store

    def query_scene(self, scene_index: int, query_id) -> Scene:
        return self.store.query_scene(scene_index, query_id)


class MixedSource:
    """Samples drawn from several sources with fixed weights.

    Index `i` stands for source `k` with probability `weights[k] / sum(weights)` and
    for a uniformly drawn item of it, both drawn from a generator seeded by
    (seed, i): deterministic per (seed, index), independent of any other index.

    Args:
      sources: the sources (each with `__len__` and `get(index, rng)`).
      weights: one positive weight per source.
      num_samples: the mix's length (an "epoch"); default the sources' total length.
      seed: the mix's seed.
    """

    def __init__(self, sources: Sequence, weights: Sequence[float],
                 num_samples: Optional[int] = None, seed: int = 0):
        if not sources:
            raise ConfigError("MixedSource: no source")
        if len(weights) != len(sources):
            raise ConfigError(f"MixedSource: {len(weights)} weights for {len(sources)} sources")
        weights = np.asarray(weights, np.float64)
        if not np.all(np.isfinite(weights)) or np.any(weights <= 0):
            raise ConfigError(f"MixedSource: weights {weights.tolist()} must all be > 0")
        empty = [position for position, source in enumerate(sources) if len(source) == 0]
        if empty:
            raise ConfigError(f"MixedSource: source(s) at position {empty} hold no sample")
        self.sources = list(sources)
        self.probabilities = weights / weights.sum()
        self.num_samples = int(num_samples if num_samples is not None
                               else sum(len(source) for source in sources))
        if self.num_samples < 1:
            raise ConfigError(f"MixedSource: num_samples={self.num_samples}: expected >= 1")
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.num_samples

    def locate(self, index: int) -> tuple[int, int]:
        """(source position, item index in that source) of mix index `index`."""
        if not 0 <= index < self.num_samples:
            raise IndexError(f"MixedSource: index {index} outside 0..{self.num_samples - 1}")
        draw = np.random.default_rng([self.seed, int(index)])
        position = int(draw.choice(len(self.sources), p=self.probabilities))
        return position, int(draw.integers(len(self.sources[position])))

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        position, item = self.locate(index)
        return self.sources[position].get(item, rng)


class ConcatSource:
    """Every item of several sources, one after the other (evaluation sets)."""

    def __init__(self, sources: Sequence):
        if not sources:
            raise ConfigError("ConcatSource: no source")
        self.sources = list(sources)
        self.offsets = np.cumsum([0] + [len(source) for source in self.sources])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(source position, item index in that source) of index `index`."""
        if not 0 <= index < len(self):
            raise IndexError(f"ConcatSource: index {index} outside 0..{len(self) - 1}")
        position = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return position, int(index - self.offsets[position])

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        position, item = self.locate(index)
        return self.sources[position].get(item, rng)


# --------------------------------------------------------------------- from the config
def _released_store(source_config, data_root: str, where: str):
    """The lazily read `SceneStore` of a released source (built on first use)."""
    root = pathlib.Path(source_config.root).expanduser()
    if data_root and not root.is_absolute():
        root = pathlib.Path(data_root).expanduser() / root
    yml = pathlib.Path(source_config.datasets_yml).expanduser() if source_config.datasets_yml \
        else root / "datasets.yml"
    if not yml.is_file():
        raise FileNotFoundError(f"{where}: datasets_yml {yml} not found (root={root})")
    dataset = gomatch_format.read_dataset_config(yml, source_config.dataset)
    # Unreadable items are left out (and reported) instead of stopping a long run.
    store = scene_store.SceneStore(scene_store.build_store(
        root, dataset, source_config.split, source_config.keypoints, on_bad="skip"))
    if store.meta["skipped_text"]:
        print(f"{where}: {store.meta['skipped_text']}")
    if not len(store):
        raise ValueError(f"{where}: dataset {source_config.dataset!r} split "
                         f"{source_config.split!r} under {root}: no readable scene")
    return store


def build_one_source(source_config, data_config, mode: str, where: str = "data"):
    """The source of one `experiment.SourceConfig`.

    `mode` "train" samples with `data_config.npts` / `outlier_rate`, "eval" with
    `val_npts` / `val_outlier_rate`.
    """
    if mode not in MODES:
        raise ConfigError(f"{where}: mode={mode!r}: expected one of {MODES}")
    training = mode == "train"
    npts = data_config.npts if training else data_config.val_npts
    outlier_rate = data_config.outlier_rate if training else data_config.val_outlier_rate
    if training and source_config.outlier_rate:
        outlier_rate = source_config.outlier_rate
    if training and source_config.npts:
        npts = source_config.npts
    topk = source_config.topk or data_config.topk
    random_topk = (data_config.random_topk if source_config.random_topk is None
                   else source_config.random_topk)
    if source_config.kind == "synthetic":
        from a2gnn_jax.data.synthetic import SyntheticSource
        if source_config.random_topk:
            raise ConfigError(f"{where}: random_topk is not built for synthetic sources (they "
                              "always take the first topk database images)")
        return SyntheticSource(source_config.scene, source_config.num_samples,
                               source_config.seed, mode=mode, topk=topk,
                               npts=tuple(npts), outlier_rate=tuple(outlier_rate),
                               inls2d_thres=data_config.inls2d_thres,
                               cache_size=source_config.cache_scenes)
    store = _released_store(source_config, data_config.root, where)
    queries = {scene.name: select_queries(scene, source_config.query_names,
                                          source_config.exclude_names,
                                          source_config.only_query_every,
                                          source_config.exclude_query_every)
               for scene in store.scenes}
    source = StoredReleasedSource(store, mode, topk=topk, npts=npts,
                                  outlier_rate=outlier_rate,
                                  inls2d_thres=data_config.inls2d_thres,
                                  random_topk=random_topk, queries=queries,
                                  retrieval_rank=source_config.retrieval_rank)
    if len(source) == 0:
        raise ValueError(f"{where}: dataset {source_config.dataset!r} under "
                         f"{source_config.root}: no query left after the query filters")
    return source


def build_source(source_configs: Sequence, data_config, mode: str, seed: int,
                 num_samples: Optional[int] = None, where: str = "data"):
    """One source for a list of `SourceConfig`s.

    Training: the source itself, or the weighted `MixedSource` of several (of
    `num_samples` per epoch, default their total). Evaluation: every item of every
    source once (`ConcatSource`; weights do not apply).
    """
    if not source_configs:
        raise ConfigError(f"{where}: no data source configured")
    sources = [build_one_source(config, data_config, mode, f"{where}[{position}]")
               for position, config in enumerate(source_configs)]
    if mode == "eval":
        return sources[0] if len(sources) == 1 else ConcatSource(sources)
    if len(sources) == 1 and num_samples is None:
        source = sources[0]
    else:
        source = MixedSource(sources, [config.weight for config in source_configs],
                             num_samples=num_samples, seed=seed)
    jitter = data_config.color_jitter
    if jitter.enabled:
        source = ColorJitterSource(source, jitter)
    if data_config.query_roll_deg < 0:
        raise ConfigError(f"data.query_roll_deg={data_config.query_roll_deg}: must be >= 0")
    if data_config.query_roll_deg:
        source = QueryRollSource(source, data_config.query_roll_deg)
    return source
