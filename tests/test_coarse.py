"""The coarse first stage of retrieval (`inference.coarse`) and its use by `localize`:
the colour embedding against a brute-force histogram, the shortlist against a sorted
brute-force ranking, the recipe's retrieval fields, and `localize.retrieve` matching only
the shortlist."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from a2gnn_jax import localize
from a2gnn_jax.inference import coarse
from a2gnn_jax.inference.recipe import COARSE_ABOVE, InferenceRecipe, get_recipe
from a2gnn_jax.map.database import DatabaseImage, LocalizationMap


def brute_force_embedding(colors: np.ndarray) -> np.ndarray:
    """The opponent-colour histogram point by point, its square root normalised."""
    counts = np.zeros(coarse.BINS)
    for r, g, b in (np.asarray(colors, np.float64) + 1) / 2:
        lr, lg, lb = (math.log(min(max(c, 0.0), 1.0) + 0.01) for c in (r, g, b))
        coords = (lr - lg, lr + lg - 2 * lb, (lr + lg + lb) / 3)
        cell = []
        for value, bins, (low, high) in zip(coords, coarse.BINS, coarse.RANGES):
            cell.append(min(max(int(math.floor((value - low) / (high - low) * bins)), 0),
                            bins - 1))
        counts[tuple(cell)] += 1
    flat = counts.ravel()
    return np.sqrt(flat / flat.sum())


@pytest.mark.parametrize("seed,count", [(0, 1), (1, 50), (2, 700)])
def test_colour_embedding_is_the_brute_force_histogram(seed, count):
    colors = np.random.default_rng(seed).uniform(-1.2, 1.2, (count, 3))   # some out of range
    got = coarse.colour_embedding(colors)
    assert got.shape == (coarse.EMBEDDING_SIZE,) and got.dtype == np.float32
    np.testing.assert_allclose(got, brute_force_embedding(colors), atol=1e-6)
    assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-5)


def test_embedding_dot_is_the_bhattacharyya_coefficient_and_empty_is_zero():
    rng = np.random.default_rng(3)
    first, second = rng.uniform(-1, 1, (80, 3)), rng.uniform(-1, 0, (60, 3))
    p, q = brute_force_embedding(first) ** 2, brute_force_embedding(second) ** 2
    assert float(coarse.colour_embedding(first) @ coarse.colour_embedding(second)) == \
        pytest.approx(float(np.sum(np.sqrt(p * q))), abs=1e-5)
    assert not coarse.colour_embedding(np.zeros((0, 3))).any()
    with pytest.raises(ValueError, match=r"expected \(n, 3\) colours"):
        coarse.colour_embedding(np.zeros((4, 2)))


def test_shortlist_is_the_sorted_scores_ties_by_order_without_the_excluded():
    rng = np.random.default_rng(4)
    colors = [rng.uniform(-1, 1, (30, 3)) for _ in range(8)]
    colors[5] = colors[2].copy()                                   # a tie: 2 before 5
    names = [f"img{i}" for i in range(8)]
    index = coarse.CoarseIndex.of_images(names, colors)
    query = coarse.colour_embedding(colors[2] * 0.9)
    scores = [float(brute_force_embedding(c) @ brute_force_embedding(colors[2] * 0.9))
              for c in colors]
    expected = sorted(range(8), key=lambda i: (-round(scores[i], 5), i))
    assert index.shortlist(query, 8) == expected
    assert index.shortlist(query, 3) == expected[:3]
    assert index.shortlist(query, 8, exclude={"img2"}) == [i for i in expected if i != 2]
    assert index.nbytes == 8 * coarse.EMBEDDING_SIZE * 4
    with pytest.raises(ValueError, match="k=0"):
        index.shortlist(query, 0)
    with pytest.raises(ValueError, match="embeddings of shape"):
        coarse.CoarseIndex(("a",), np.zeros((2, coarse.EMBEDDING_SIZE), np.float32))


@pytest.mark.parametrize("retrieval,size,expected", [
    ("auto", COARSE_ABOVE, "exhaustive"), ("auto", COARSE_ABOVE + 1, "coarse"),
    ("exhaustive", 10 ** 5, "exhaustive"), ("coarse", 5, "coarse")])
def test_recipe_retrieval_for_a_map_size(retrieval, size, expected):
    assert get_recipe("default", retrieval=retrieval).retrieval_for(size) == expected


@pytest.mark.parametrize("field,value", [("retrieval", "global"), ("coarse_shortlist", 0),
                                         ("coarse_shortlist", 2.5)])
def test_recipe_refuses_bad_retrieval_fields(field, value):
    with pytest.raises(ValueError, match=field):
        InferenceRecipe(**{field: value})


def test_recipe_round_trips_its_retrieval_fields():
    recipe = get_recipe("default", retrieval="coarse", coarse_shortlist=12)
    assert InferenceRecipe.from_dict(recipe.to_dict()) == recipe


def _image(name: str, colors: np.ndarray) -> DatabaseImage:
    n = len(colors)
    return DatabaseImage(image_id=name, name=name, point_ids=np.arange(n, dtype=np.int64),
                         pts3d=np.zeros((n, 2), np.float32), xyz=np.zeros((n, 3), np.float32),
                         color3d=colors.astype(np.float32))


def test_localize_retrieve_matches_only_the_coarse_shortlist():
    rng = np.random.default_rng(5)
    palettes = [rng.uniform(-1, 1, 3) for _ in range(6)]
    database = [_image(f"db{i}", np.clip(palettes[i] + 0.05 * rng.normal(size=(40, 3)), -1, 1))
                for i in range(6)]
    localization_map = LocalizationMap(name="m", database=database, cameras={},
                                       detection=None)
    index = localize.coarse_index_of(localization_map)
    query_colors = np.clip(palettes[3] + 0.05 * rng.normal(size=(50, 3)), -1, 1)
    query = localize.QueryImage(name="q", map_name="db3", K=np.eye(3), intrinsics="map",
                                pts2d=np.zeros((50, 2), np.float32),
                                color2d=query_colors.astype(np.float32))
    seen = []

    def matcher(query_image, images):     # image dbI gets I + 1 accepted matches
        seen.append([image.name for image in images])
        scores = []
        for image in images:
            table = np.zeros((len(image.point_ids), 50))
            table[np.arange(int(image.name[2:]) + 1), 0] = 0.9
            scores.append(table)
        return scores

    expected = index.shortlist(coarse.colour_embedding(query_colors), 3, exclude={"db3"})
    kept, scores = localize.retrieve(query, localization_map, None, 2, matcher,
                                     coarse_index=index, coarse_shortlist=3)
    assert seen == [[database[i].name for i in expected]] and "db3" not in seen[0]
    assert [image.name for image in kept] == [f"db{i}" for i in sorted(expected)[::-1][:2]]
    assert [int((table > 0).sum()) for table in scores] == [i + 1 for i in
                                                            sorted(expected)[::-1][:2]]
    # without the index every database image but the query's own is matched
    seen.clear()
    localize.retrieve(query, localization_map, None, 2, matcher)
    assert seen == [[f"db{i}" for i in range(6) if i != 3]]
    # an index of another map is refused
    other = coarse.CoarseIndex.of_images(["x"], [np.zeros((3, 3))])
    with pytest.raises(ValueError, match="not of this map"):
        localize.retrieve(query, localization_map, None, 2, matcher, coarse_index=other)


def test_spread_is_zero_for_alike_images_and_the_hellinger_distance_otherwise():
    grey = np.full((30, 3), 0.2)
    alike = coarse.CoarseIndex.of_images(["a", "b", "c"], [grey, grey, grey[:5]])
    assert alike.spread == pytest.approx(0.0, abs=1e-6)
    # two images of one colour each in different bins: their normalised mean is
    # (e1 + e2) / sqrt(2), each one's Hellinger distance to it sqrt(1 - 1 / sqrt(2))
    red, blue = np.tile([0.9, -0.9, -0.9], (10, 1)), np.tile([-0.9, -0.9, 0.9], (10, 1))
    apart = coarse.CoarseIndex.of_images(["r", "b", "empty"], [red, blue, np.zeros((0, 3))])
    assert apart.spread == pytest.approx(math.sqrt(1 - 1 / math.sqrt(2)), rel=1e-6)
    assert coarse.CoarseIndex.of_images(["one"], [red]).spread == 0.0


@pytest.mark.parametrize("retrieval,grey,expected", [
    ("auto", False, "coarse"), ("auto", True, "exhaustive"),
    ("coarse", True, "coarse"), ("exhaustive", False, "exhaustive")])
def test_first_stage_falls_back_to_exhaustive_on_a_map_without_colour_spread(
        retrieval, grey, expected, capsys):
    rng = np.random.default_rng(8)
    size = COARSE_ABOVE + 1
    database = [_image(f"db{i}", np.full((20, 3), 0.3) if grey
                       else np.clip(rng.uniform(-1, 1, 3) + 0.05 * rng.normal(size=(20, 3)),
                                    -1, 1)) for i in range(size)]
    localization_map = LocalizationMap(name="m", database=database, cameras={},
                                       detection=None)
    index = localize.first_stage(get_recipe("default", retrieval=retrieval), localization_map)
    out, err = capsys.readouterr()
    assert (index is not None) == (expected == "coarse")
    assert f"retrieval: {expected}" in out
    assert ("nearly the same colours" in err) == grey


SHARDED_COARSE_SCRIPT = """
import json, sys
import jax, numpy as np
from a2gnn_jax import sharded_retrieval
from a2gnn_jax.inference import coarse
rng = np.random.default_rng(6)
names = [f"img{i}" for i in range(11)]                  # not a multiple of 2 devices
index = coarse.CoarseIndex.of_images(names, [rng.uniform(-1, 1, (40, 3)) for _ in names])
sharded = sharded_retrieval.ShardedCoarseIndex(index, sharded_retrieval.device_mesh())
query = coarse.colour_embedding(rng.uniform(-1, 1, (60, 3)))
print(json.dumps({"devices": sharded.num_devices,
                  "per_device": sorted(sharded.bytes_per_device().values()),
                  "scores": sharded.scores(query).tolist(),
                  "one": index.scores(query).tolist(),
                  "sharded": sharded.shortlist(query, 5, exclude={"img3"}),
                  "single": index.shortlist(query, 5, exclude={"img3"})}))
"""


def test_sharded_coarse_index_on_two_devices_gives_the_one_device_shortlist():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    completed = subprocess.run([sys.executable, "-c", SHARDED_COARSE_SCRIPT], env=env,
                               capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    assert result["per_device"] == [6 * coarse.EMBEDDING_SIZE * 4] * 2   # 12 rows, 6 each
    np.testing.assert_allclose(result["scores"], result["one"], rtol=1e-6)
    assert result["sharded"] == result["single"] and 3 not in result["sharded"]
