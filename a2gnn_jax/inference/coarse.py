"""The coarse first stage of retrieval: a colour embedding per image, descriptor-free.

Without `--pairs` or a prior pose, `localize` must find the database images a query sees.
Matching it against every database image costs ~80 ms an image on 2 CPU cores
(docs/benchmarks.md, "Map size"), so above a few hundred images a cheaper first stage
ranks them and only its shortlist is matched by the network (`localize.retrieve`;
`recipe.retrieval`, `recipe.coarse_shortlist`).

The first stage compares colour distributions, the one appearance cue a descriptor-free
map keeps: each image is summarised by the histogram of its points' colours in an
opponent colour space (log red/green, log yellow/blue, log brightness; 6 x 6 x 6 bins),
the query's from its keypoints' pixel colours, a database image's from its tied 3D
points' colours (the map's own point colours: nothing else is stored). The square root
of the normalised histogram (216 floats, unit L2 norm) makes the dot product of two
embeddings their Bhattacharyya coefficient; every database image is scored by one
matrix product and the `shortlist` best are kept (ties by map order).

What it is worth, measured (docs/benchmarks.md, "Coarse retrieval"): on one map of the
15 shared real scenes (375 images, 90 leave-one-out queries) its first 10 hold half of
a query's 10 most co-visible images (its first 30, three quarters), and the network on
those 10 localises as many queries as on all 375, in 0.8-1.1 s a query instead of ~23 s.
On synthetic plazas drawn from one generator (one façade palette) it tells the plazas
apart barely better than chance at 10,000 images. It finds the right *scene* more often
than the right *images* of it.

    index = CoarseIndex.of_images(names, colours)       # once per map
    order = index.shortlist(colour_embedding(query_colours), k=10, exclude={"img.jpg"})
"""
from __future__ import annotations

import dataclasses
from typing import Collection, Optional, Sequence

import numpy as np

BINS = (6, 6, 6)
# Ranges of the opponent coordinates (natural log of colours in (0, 1]; values outside
# fall in the edge bins).
RANGES = ((-1.5, 1.5), (-2.5, 2.5), (-3.0, 0.5))
EMBEDDING_SIZE = int(np.prod(BINS))
COLOUR_FLOOR = 1e-2     # added to colours in [0, 1] before the log (black stays finite)
# Below this `CoarseIndex.spread` the images' colours are too alike to rank them (a map of
# one grey value, or without colours); the 15 shared scenes, each alone, spread 0.065-0.25.
MIN_SPREAD = 0.01


def opponent_colours(colors: np.ndarray) -> np.ndarray:
    """(n, 3) colours in [-1, 1] (the network's inputs) -> (n, 3) opponent coordinates:
    log(r / g), log(r g / b^2), mean log brightness."""
    unit = (np.asarray(colors, np.float64) + 1.0) / 2.0
    logs = np.log(np.clip(unit, 0.0, 1.0) + COLOUR_FLOOR)
    return np.stack([logs[:, 0] - logs[:, 1], logs[:, 0] + logs[:, 1] - 2 * logs[:, 2],
                     logs.mean(axis=1)], axis=1)


def _bin_index(values: np.ndarray) -> np.ndarray:
    """(n, 3) opponent coordinates -> (n,) flat bin index (edge bins take what is outside)."""
    index = np.zeros(len(values), np.int64)
    for axis, (bins, (low, high)) in enumerate(zip(BINS, RANGES)):
        position = np.floor((values[:, axis] - low) / (high - low) * bins).astype(np.int64)
        index = index * bins + np.clip(position, 0, bins - 1)
    return index


def colour_embedding(colors: np.ndarray) -> np.ndarray:
    """(n, 3) colours in [-1, 1] -> (EMBEDDING_SIZE,) float32: the square root of their
    normalised opponent-colour histogram (unit L2 norm; zeros for n = 0)."""
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[1] != 3:
        raise ValueError(f"colour embedding: expected (n, 3) colours, got shape {colors.shape}")
    counts = np.bincount(_bin_index(opponent_colours(colors)), minlength=EMBEDDING_SIZE)
    total = counts.sum()
    if total == 0:
        return np.zeros(EMBEDDING_SIZE, np.float32)
    return np.sqrt(counts / total).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class CoarseIndex:
    """The first stage's view of a map: one embedding per database image.

    Attributes:
      names: (D,) database image names, in map order.
      embeddings: (D, EMBEDDING_SIZE) float32, one `colour_embedding` per image.
    """

    names: tuple[str, ...]
    embeddings: np.ndarray

    def __post_init__(self):
        if self.embeddings.shape != (len(self.names), EMBEDDING_SIZE):
            raise ValueError(f"coarse index: embeddings of shape {self.embeddings.shape} for "
                             f"{len(self.names)} images (expected (D, {EMBEDDING_SIZE}))")

    @classmethod
    def of_images(cls, names: Sequence[str], colors: Sequence[np.ndarray]) -> "CoarseIndex":
        """The index of database images `names` with their points' (n_i, 3) colours."""
        embeddings = (np.stack([colour_embedding(c) for c in colors]) if len(names)
                      else np.zeros((0, EMBEDDING_SIZE), np.float32))
        return cls(tuple(names), embeddings)

    @property
    def nbytes(self) -> int:
        return int(self.embeddings.nbytes)

    @property
    def spread(self) -> float:
        """How much the images' colours differ: the mean Hellinger distance of their
        embeddings to the normalised mean embedding (0 when all alike; images without
        points left out; 0 for fewer than two images)."""
        kept = self.embeddings[np.linalg.norm(self.embeddings, axis=1) > 0].astype(np.float64)
        if len(kept) < 2:
            return 0.0
        mean = kept.mean(axis=0)
        mean /= np.linalg.norm(mean)
        return float(np.sqrt(np.clip(1.0 - kept @ mean, 0.0, 1.0)).mean())

    def scores(self, query_embedding: np.ndarray) -> np.ndarray:
        """(D,) float32 similarity of every database image to the query (higher: closer)."""
        return self.embeddings @ np.asarray(query_embedding, np.float32)

    def shortlist(self, query_embedding: np.ndarray, k: int,
                  exclude: Optional[Collection[str]] = None) -> list[int]:
        """Indices into `names` of the `k` best-scored images (`rank_scores`)."""
        return rank_scores(self.scores(query_embedding), self.names, k, exclude)


def rank_scores(scores: np.ndarray, names: Sequence[str], k: int,
                exclude: Optional[Collection[str]] = None) -> list[int]:
    """Indices of the `k` highest of the (D,) `scores`, best first (ties by index);
    images named in `exclude` are never among them."""
    if k < 1:
        raise ValueError(f"coarse shortlist: k={k} must be >= 1")
    scores = np.asarray(scores, np.float64).copy()
    if exclude:
        excluded = set(exclude)
        scores[[i for i, name in enumerate(names) if name in excluded]] = -np.inf
    order = np.argsort(-scores, kind="stable")
    return [int(i) for i in order[:k] if np.isfinite(scores[i])]
