"""Which database images a query is matched against (step 3 of the package docstring):
an hloc pairs file, the co-visibility of a prior pose, or the candidates matched and
ranked by their accepted matches: every database image, or the colour first stage's
shortlist (`first_stage`, `coarse_candidates`: `inference.coarse`); after a first pose
on that shortlist, the images the pose sees best (`second_round_index`:
`inference.second_round`; the round itself is `localization.second_round`)."""
from __future__ import annotations

import pathlib
import sys
from typing import Optional

import numpy as np

from a2gnn_jax.inference import coarse
from a2gnn_jax.inference.second_round import PointIndex
from a2gnn_jax.map.database import DatabaseImage, LocalizationMap
from a2gnn_jax.map.retrieval import rank_by_prior_pose
from a2gnn_jax.inference.recipe import DEFAULT_COARSE_SHORTLIST, InferenceRecipe
from a2gnn_jax.localize.matching import Matcher
from a2gnn_jax.localize.query import QueryFailure, QueryImage


def _pairs_of(query: QueryImage, pairs: dict[str, list[str]]) -> Optional[list[str]]:
    for name in (query.name, query.map_name, pathlib.PurePosixPath(query.name).name):
        if name is not None and name in pairs:
            return pairs[name]
    return None


def coarse_index_of(localization_map: LocalizationMap) -> coarse.CoarseIndex:
    """The coarse first stage's index of the map's database images (their tied points'
    colours), in the map's order."""
    return coarse.CoarseIndex.of_images([image.name for image in localization_map.database],
                                        [image.color3d for image in localization_map.database])


def coarse_candidates(query: QueryImage, coarse_index: coarse.CoarseIndex, k: int) -> list[int]:
    """Indices into the index's images (the map's database, in order) of the `k` whose
    colours are closest to the query's keypoints' (never the query's own map image)."""
    return coarse_index.shortlist(coarse.colour_embedding(query.color2d), k,
                                  exclude={query.map_name} if query.map_name else None)


def first_stage(recipe: InferenceRecipe, localization_map: LocalizationMap
                ) -> Optional[coarse.CoarseIndex]:
    """The coarse index `retrieve` shortlists with for this map, or None to match every
    database image (`recipe.retrieval_for` the map's size). A map whose images' colours do
    not spread (`coarse.MIN_SPREAD`) is matched exhaustively under `auto` and keeps the
    asked-for coarse stage otherwise, with a warning either way. Says which on stdout."""
    size = len(localization_map.database)
    index = None
    if recipe.retrieval_for(size) == "coarse":
        index = coarse_index_of(localization_map)
        if index.spread < coarse.MIN_SPREAD:
            fallback = recipe.retrieval == "auto"
            print(f"warning: the map's images all have nearly the same colours (spread "
                  f"{index.spread:.3f} < {coarse.MIN_SPREAD}), so the coarse first stage "
                  f"cannot rank them; "
                  + ("matching all of them instead" if fallback else
                     "--retrieval coarse keeps its shortlist (mostly in map order)"),
                  file=sys.stderr)
            if fallback:
                index = None
    if index is not None:
        second = (", then the ones its pose sees best (--no-second-round: not)"
                  if recipe.second_round else "")
        print(f"retrieval: coarse (the network matches the {min(recipe.coarse_shortlist, size)}"
              f" of the {size} database images whose colours are closest to each query's"
              f"{second}; --retrieval exhaustive matches all)")
    else:
        print(f"retrieval: exhaustive (the network matches all {size} database images; "
              f"--retrieval coarse shortlists them first)")
    return index


def second_round_index(recipe: InferenceRecipe, localization_map: LocalizationMap,
                       coarse_index: Optional[coarse.CoarseIndex]) -> Optional[PointIndex]:
    """The point index of the second round (`inference.second_round`) when the recipe
    asks for one and the map is searched by the coarse first stage, else None."""
    if not recipe.second_round or coarse_index is None:
        return None
    database = localization_map.database
    return PointIndex.of_images([image.name for image in database],
                                [image.point_ids for image in database],
                                [image.xyz for image in database])


def retrieve(query: QueryImage, localization_map: LocalizationMap,
             pairs: Optional[dict[str, list[str]]], topk: int, matcher: Matcher,
             prior_poses: Optional[dict[str, tuple[np.ndarray, np.ndarray]]] = None,
             coarse_index: Optional[coarse.CoarseIndex] = None,
             coarse_shortlist: int = DEFAULT_COARSE_SHORTLIST
             ) -> tuple[list[DatabaseImage], list[np.ndarray]]:
    """The query's database images (at most `topk`) and their accepted matches' scores
    (`Matcher`: (n_i, M), > 0 where accepted).

    With `pairs`: its listed images in order; with `prior_poses` (name -> (R, t)): the
    images with the most tied points seen from the query's prior pose
    (`map.retrieval.rank_by_prior_pose`); without either: the candidates matched, the
    `topk` with the most accepted matches kept (ties by name). The candidates are every
    database image, or with `coarse_index` (`coarse_index_of(localization_map)`) the
    `coarse_shortlist` its colour first stage scores best. The query's own map image is
    never among them.
    """
    def is_query(image: DatabaseImage) -> bool:
        return query.map_name is not None and image.name == query.map_name

    if prior_poses is not None:
        prior = _pairs_of(query, prior_poses)
        if prior is None:
            raise QueryFailure("no line for this query in the prior pose file")
        candidates = [image for image in localization_map.database if not is_query(image)]
        ranked = rank_by_prior_pose([image.name for image in candidates],
                                    [image.xyz for image in candidates], query.K, *prior,
                                    *query.image_size, topk)
        if not ranked:
            raise QueryFailure("no database point is in view from the prior pose")
        pairs = {query.name: ranked}

    if pairs is not None:
        listed = _pairs_of(query, pairs)
        if listed is None:
            raise QueryFailure("no line for this query in the pairs file")
        chosen, unknown = [], []
        for name in listed:
            image = localization_map.find_database(name)
            if image is None:
                unknown.append(name)
            elif not is_query(image) and all(image.name != other.name for other in chosen):
                chosen.append(image)
        if not chosen:
            detail = f" ({len(unknown)} unknown or unusable: {', '.join(unknown[:3])})" \
                if unknown else ""
            raise QueryFailure(f"no usable database image in the pairs file{detail}")
        chosen = chosen[:topk]
        return chosen, matcher(query, chosen)

    candidates = [image for image in localization_map.database if not is_query(image)]
    if not candidates:
        raise QueryFailure("the map has no usable database image")
    if coarse_index is not None:
        if coarse_index.names != tuple(image.name for image in localization_map.database):
            raise ValueError("coarse retrieval: the index is not of this map's database images")
        candidates = [localization_map.database[i]
                      for i in coarse_candidates(query, coarse_index, coarse_shortlist)]
    scores = matcher(query, candidates)
    counts = [int((image_scores > 0).sum()) for image_scores in scores]
    order = sorted(range(len(candidates)), key=lambda i: (-counts[i], candidates[i].name))
    kept = order[:topk]
    return [candidates[i] for i in kept], [scores[i] for i in kept]
