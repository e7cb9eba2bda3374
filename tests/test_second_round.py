"""The second round of retrieval (`inference.second_round`, `localize.second_round`): the
point index against brute-force incidence and components, the ranking against
brute-force guided matches counted per image, and the round on a scene whose pose and
matches are exact: it matches the images the first pose sees best, reusing the first
round's matches, and solves the true pose."""
import numpy as np
import pytest

from a2gnn_jax import cli, localize
from a2gnn_jax.inference import coarse
from a2gnn_jax.inference.recipe import InferenceRecipe, get_recipe
from a2gnn_jax.inference.second_round import PointIndex
from a2gnn_jax.map.database import DatabaseImage, LocalizationMap


def brute_force_components(point_ids):
    """Images joined when they share a point id, by repeated merging."""
    labels = list(range(len(point_ids)))
    changed = True
    while changed:
        changed = False
        for i in range(len(point_ids)):
            for j in range(len(point_ids)):
                if (labels[i] != labels[j]
                        and set(point_ids[i].tolist()) & set(point_ids[j].tolist())):
                    labels[i] = labels[j] = min(labels[i], labels[j])
                    changed = True
    return labels


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_point_index_is_the_brute_force_incidence_and_components(seed):
    rng = np.random.default_rng(seed)
    groups = [np.arange(0, 30), np.arange(100, 140), np.arange(500, 505)]
    point_ids, xyz_of = [], {}
    for _ in range(9):
        group = groups[rng.integers(len(groups))]
        ids = rng.choice(group, rng.integers(1, len(group)), replace=False)
        point_ids.append(ids)
        for i in ids:
            xyz_of.setdefault(int(i), rng.normal(size=3))
    xyz = [np.asarray([xyz_of[int(i)] for i in ids]) for ids in point_ids]
    index = PointIndex.of_images([f"im{i}" for i in range(9)], point_ids, xyz)
    distinct = sorted(xyz_of)
    assert np.allclose(index.xyz, [xyz_of[i] for i in distinct])
    dense = np.zeros((9, len(distinct)))
    for image, ids in enumerate(point_ids):
        for i in ids:
            dense[image, distinct.index(int(i))] = 1
    assert np.array_equal(index.incidence.toarray(), dense)
    labels = brute_force_components(point_ids)
    for i in range(9):
        for j in range(9):
            assert (index.component[i] == index.component[j]) == (labels[i] == labels[j])
    for c, rows in enumerate(index.component_points):
        images = np.flatnonzero(index.component == c)
        assert set(rows.tolist()) == set(np.flatnonzero(dense[images].sum(axis=0)).tolist())


def brute_force_counts(bearings, index, R, t, radius, images):
    """Guided matches per image: mutual nearest neighbours under the pose by a full
    distance matrix, over the points of `images`' component(s)."""
    components = {int(index.component[i]) for i in images}
    rows = np.concatenate([index.component_points[c] for c in sorted(components)])
    camera = index.xyz[rows] @ R.T + t
    front = camera[:, 2] > 1e-6
    projected = camera[:, :2] / np.where(front, camera[:, 2], 1.0)[:, None]
    distance = np.linalg.norm(projected[:, None] - bearings[None], axis=2)
    distance[~front] = np.inf
    hit = set()
    for p in range(len(rows)):
        k = int(np.argmin(distance[p]))
        if distance[p, k] < radius and int(np.argmin(distance[:, k])) == p:
            hit.add(int(rows[p]))
    dense = index.incidence.toarray()
    return {i: int(sum(dense[i, p] for p in hit)) for i in range(len(index.names))}


def _scene(seed, seen_per_image=(5, 40, 25, 0, 12), other_component=True):
    """Points in front of an identity camera; image i holds `seen_per_image[i]` (at most
    120 in all) of the
    points the query sees plus points it does not; the query's keypoints are its points'
    projections (jittered) among distractors. The last image holds the same coordinates
    under other ids (another component) when `other_component`."""
    rng = np.random.default_rng(seed)
    seen = rng.uniform([-1, -1, 4], [1, 1, 8], (120, 3))
    unseen = rng.uniform([-1, -1, -8], [1, 1, -4], (200, 3))       # behind the camera
    xyz = np.concatenate([seen, unseen])
    bearings = seen[:, :2] / seen[:, 2:] + rng.normal(0, 1e-4, (120, 2))
    bearings = np.concatenate([bearings, rng.uniform(-0.5, 0.5, (60, 2))])
    point_ids, points, start = [], [], 0
    for count in seen_per_image:
        # point 120 (behind the camera) links every image: one component
        ids = np.concatenate([np.arange(start, start + count),
                              121 + rng.choice(199, 30, replace=False), [120]])
        ids = np.unique(ids)
        start += count
        point_ids.append(ids)
        points.append(xyz[ids])
    if other_component:
        point_ids.append(np.arange(10 ** 6, 10 ** 6 + 50))
        points.append(seen[:50])
    return bearings.astype(np.float32), point_ids, points


@pytest.mark.parametrize("seed", [0, 1])
def test_rank_is_the_brute_force_guided_match_count_in_the_seeds_component(seed):
    bearings, point_ids, points = _scene(seed)
    names = [f"im{i}" for i in range(len(point_ids))]
    index = PointIndex.of_images(names, point_ids, points)
    R, t, radius = np.eye(3), np.zeros(3), 0.004
    counts = brute_force_counts(bearings, index, R, t, radius, [0])
    expected = sorted((i for i in range(len(names)) if counts[i] > 0),
                      key=lambda i: (-counts[i], names[i]))
    ranked = index.rank(bearings, R, t, seeds=[0], radius=radius, k=10)
    assert ranked == expected
    assert len(names) - 1 not in ranked          # same coordinates, another component
    assert ranked[0] == 1 and ranked[1] == 2     # most of the query's points first
    assert index.rank(bearings, R, t, [0], radius, k=2) == expected[:2]
    assert 1 not in index.rank(bearings, R, t, [0], radius, 10, exclude={"im1"})
    # seeded in the other component, only its image can be drawn in
    assert index.rank(bearings, R, t, [len(names) - 1], radius, 10) == [len(names) - 1]
    with pytest.raises(ValueError, match="k=0"):
        index.rank(bearings, R, t, [0], radius, 0)


def _database(point_ids, points, colours):
    return [DatabaseImage(image_id=f"im{i}", name=f"im{i}", point_ids=np.asarray(ids),
                          pts3d=np.zeros((len(ids), 2), np.float32),
                          xyz=np.asarray(xyz, np.float32),
                          color3d=np.tile(colours[i], (len(ids), 1)).astype(np.float32))
            for i, (ids, xyz) in enumerate(zip(point_ids, points))]


def test_localize_second_round_matches_what_the_first_pose_sees_and_solves_it():
    bearings, point_ids, points = _scene(3, seen_per_image=(10, 40, 30, 0, 20, 10),
                                         other_component=False)
    colours = np.linspace(-0.9, 0.9, len(point_ids))[:, None] * np.ones(3)
    database = _database(point_ids, points, colours)
    localization_map = LocalizationMap(name="m", database=database, cameras={},
                                       detection=None)
    query = localize.QueryImage(name="q", map_name=None, K=np.eye(3), intrinsics="map",
                                pts2d=bearings,
                                color2d=np.tile(colours[5], (len(bearings), 1)).astype(
                                    np.float32))
    calls = []

    def matcher(query_image, images):    # exact matches: point j <-> keypoint j, j < 120
        calls.append([image.name for image in images])
        tables = []
        for image in images:
            table = np.zeros((len(image.point_ids), len(bearings)))
            for row, point in enumerate(image.point_ids):
                if point < 120:
                    table[row, point] = 0.9
            tables.append(table)
        return tables

    recipe = get_recipe("default", topk=2, coarse_shortlist=2, retrieval="coarse")
    coarse_index = localize.coarse_index_of(localization_map)
    databases, scores = localize.retrieve(query, localization_map, None, recipe.topk, matcher,
                                          coarse_index=coarse_index, coarse_shortlist=2)
    first = [image.name for image in databases]
    assert set(first) <= {"im0", "im5", "im4"} and len(first) == 2   # the colour's nearest
    solution, _ = localize.solve_query(query, databases, scores, recipe)
    point_index = localize.second_round_index(recipe, localization_map, coarse_index)
    second = localize.second_round(query, localization_map, matcher, recipe, point_index,
                                   databases, scores, solution)
    assert second is not None
    chosen, chosen_scores, second_solution, _ = second
    assert [image.name for image in chosen] == ["im1", "im2"]     # most seen points
    assert calls[-1] == ["im1", "im2"]                           # only those matched anew
    assert second_solution.success and second_solution.num_inliers >= 60
    assert np.allclose(second_solution.R, np.eye(3), atol=1e-3)
    assert np.allclose(second_solution.t, 0, atol=1e-3)
    # the first round's matches are reused, not matched again
    calls.clear()
    reuse = localize.second_round(query, localization_map, matcher,
                                  get_recipe("default", topk=3), point_index, chosen,
                                  chosen_scores, second_solution)
    assert [image.name for image in reuse[0]] == ["im1", "im2", "im4"]
    assert calls == [["im4"]]
    # nothing new to match (the first round had them all): the first round stands
    calls.clear()
    assert localize.second_round(query, localization_map, matcher, recipe, point_index,
                                 reuse[0], reuse[1], reuse[2]) is None
    assert calls == []
    # no point index: none is built unless the recipe asks and the map is searched coarse
    assert localize.second_round_index(get_recipe("default", second_round=False),
                                       localization_map, coarse_index) is None
    assert localize.second_round_index(recipe, localization_map, None) is None


def test_second_round_is_a_recipe_field_of_the_default_recipe_and_a_flag():
    assert get_recipe("default").second_round is True
    assert get_recipe("reference").second_round is False
    recipe = get_recipe("default", second_round=False)
    assert InferenceRecipe.from_dict(recipe.to_dict()) == recipe
    old = {key: value for key, value in get_recipe("default").to_dict().items()
           if key != "second_round"}     # a recipe file written before the field existed
    assert InferenceRecipe.from_dict(old).second_round is False
    with pytest.raises(ValueError, match="second_round"):
        InferenceRecipe(second_round=1)
    assert "--second-round" in cli.RECIPE_FLAGS.values()
    args = localize.parse_args(["--map", "m", "--queries", "q.jpg", "--out", "p.txt",
                                "--no-second-round"])
    assert args.inference.second_round is False
    args = localize.parse_args(["--map", "m", "--queries", "q.jpg", "--out", "p.txt"])
    assert args.inference.second_round is True
