"""The second round of retrieval: the database images the first pose sees best.

The coarse first stage (`inference.coarse`) finds the right scene far more often than the
right images of it: its shortlist of 10 holds about half of a query's 10 most co-visible
map images. Once the network's matches on that shortlist give a pose, even one the
acceptance rule refuses, the map itself says which images see what the query sees: the
map points that pose projects next to one of the query's keypoints (mutual nearest
neighbours within a radius: the guided matching of `inference.refinement`) belong to
the images the query shares points with. Those images, most such points first, are
matched and the pose solved again (`localize.second_round`); the second pose is kept when
the acceptance rule takes it.

Only images of the co-visibility component of the first pose's images take part (images
linked by shared points: one COLMAP model, or one scene of a map of several), so points
of another model that happen to fall in the frustum cannot draw its images in.

Measured (docs/benchmarks.md, "Coarse retrieval"): on the map of the 15 shared scenes the
shortlist then holds 0.65 of the co-visible images instead of 0.50 (0.91 on the
queries it gets right), and 2 more of 171 queries are right (4 more of another 90),
none fewer, for 0.4-0.5 s more a query.

    index = PointIndex.of_images(names, point_ids, xyz)      # once per map
    order = index.rank(bearing_vectors, R, t, seeds=[3], radius=0.004, k=10)
"""
from __future__ import annotations

import dataclasses
from typing import Collection, Optional, Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from a2gnn_jax.inference.refinement import guided_matches

# The guided-matching radius, in units of the RANSAC threshold: the first radius of the
# pose refinement (`refinement.GuidedRefinement.radius_factors`), the basin of a pose
# that RANSAC found on the network's matches.
RADIUS_FACTOR = 4.0


@dataclasses.dataclass(frozen=True)
class PointIndex:
    """The map's tied points, which images hold them, and the images' components.

    Attributes:
      names: (D,) the database images' names, in the map's order.
      xyz: (P, 3) float64 the distinct tied points.
      incidence: (D, P) sparse, 1 where image d holds point p.
      component: (D,) int64 the co-visibility component of each image.
      component_points: per component, the (p_c,) rows of its points.
    """

    names: tuple[str, ...]
    xyz: np.ndarray
    incidence: scipy.sparse.csr_matrix
    component: np.ndarray
    component_points: tuple[np.ndarray, ...]

    @classmethod
    def of_images(cls, names: Sequence[str], point_ids: Sequence[np.ndarray],
                  xyz: Sequence[np.ndarray]) -> "PointIndex":
        """The index of D images: their names, (n_i,) point ids and (n_i, 3) points (a
        point seen by several images is one point)."""
        if not (len(names) == len(point_ids) == len(xyz)):
            raise ValueError(f"PointIndex: {len(names)} names, {len(point_ids)} id arrays "
                             f"and {len(xyz)} point arrays: expected one of each per image")
        counts = np.asarray([len(ids) for ids in point_ids], np.int64)
        all_ids = (np.concatenate([np.asarray(ids, np.int64) for ids in point_ids])
                   if len(names) else np.zeros(0, np.int64))
        distinct, first, column = np.unique(all_ids, return_index=True, return_inverse=True)
        stacked = (np.concatenate([np.asarray(points, np.float64).reshape(-1, 3)
                                   for points in xyz]) if len(names) else np.zeros((0, 3)))
        row = np.repeat(np.arange(len(names)), counts)
        incidence = scipy.sparse.csr_matrix(
            (np.ones(len(row), np.float32), (row, column)), shape=(len(names), len(distinct)))
        incidence.sum_duplicates()
        incidence.data[:] = 1.0
        # Images and points as one bipartite graph: its components are the images'.
        graph = scipy.sparse.bmat([[None, incidence], [incidence.T, None]], format="csr")
        _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
        image_label, point_label = labels[:len(names)], labels[len(names):]
        image_labels, component = np.unique(image_label, return_inverse=True)
        point_component = np.searchsorted(image_labels, point_label)  # every point has an image
        order = np.argsort(point_component, kind="stable")
        bounds = np.searchsorted(point_component[order], np.arange(len(image_labels) + 1))
        component_points = tuple(order[bounds[c]:bounds[c + 1]]
                                 for c in range(len(image_labels)))
        return cls(tuple(names), stacked[first], incidence, component.astype(np.int64),
                   component_points)

    @property
    def position(self) -> dict[str, int]:
        """Image name -> its index in `names`."""
        return self._position

    def __post_init__(self):
        object.__setattr__(self, "_position", {name: i for i, name in enumerate(self.names)})
        # each image's place in name order (`rank`'s ties), computed once
        by_name = sorted(range(len(self.names)), key=lambda i: self.names[i])
        name_rank = np.empty(len(self.names), np.int64)
        name_rank[by_name] = np.arange(len(self.names))
        object.__setattr__(self, "_name_rank", name_rank)

    @property
    def nbytes(self) -> int:
        return int(self.xyz.nbytes + self.incidence.data.nbytes + self.incidence.indices.nbytes
                   + self.incidence.indptr.nbytes + self.component.nbytes
                   + sum(points.nbytes for points in self.component_points))

    def rank(self, bearing_vectors: np.ndarray, R: np.ndarray, t: np.ndarray,
             seeds: Collection[int], radius: float, k: int,
             exclude: Optional[Collection[str]] = None) -> list[int]:
        """The images the pose sees best: indices into `names`, at most `k`.

        Args:
          bearing_vectors: (M, 2) the query's keypoints, normalised coordinates.
          R: (3, 3), t: (3,) the first pose, world-to-camera.
          seeds: indices of the images the first pose was solved on; the images of their
            components take part.
          radius: the guided-matching radius, normalised units.
          k: images to keep.
          exclude: names never kept (the query's own map image).
        Returns:
          indices, most guided matches first (ties by name); images with none are left out.
        """
        if k < 1:
            raise ValueError(f"second round: k={k} must be >= 1")
        components = sorted({int(self.component[i]) for i in seeds})
        if not components:
            return []
        rows = np.concatenate([self.component_points[c] for c in components])
        point_index, _ = guided_matches(bearing_vectors, self.xyz[rows], R, t, radius)
        hit = np.zeros(self.incidence.shape[1], np.float32)
        hit[rows[point_index]] = 1.0
        counts = np.asarray(self.incidence @ hit).ravel()
        excluded = set(exclude or ())
        order = np.lexsort((self._name_rank, -counts))
        return [int(i) for i in order
                if counts[i] > 0 and self.names[i] not in excluded][:k]
