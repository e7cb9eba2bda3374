"""Every test-time choice in one frozen dataclass, and the named presets.

    from a2gnn_jax.inference.recipe import get_recipe
    recipe = get_recipe("accurate", topk=1)          # a preset, one field overridden

The presets, as hloc names its configurations (`RECIPES`):

- `reference`: the papers' evaluation exactly (the reference benchmark): the matches of
  each database image merged by max score (merge "after"), OpenCV AP3P PnP-RANSAC with
  1000 iterations, no refinement, one plain network pass. evaluate.py's default.
- `default`: what `localize` does: top-10 database images, solved from several match
  sets of their merged matches, the pose with the most inliers kept (merge "best": the
  merged accepted cells, their one-to-one part and each image's own), COLMAP's
  LO-RANSAC with 10000 trials (as hloc), the pose refined by guided matching, accepted
  with at least 10 RANSAC inliers (8 with a single image or merge "mutual"). Measured
  against merge "mutual" on 208 leave-one-out queries of seven unseen scenes: +5.7 AUC@5
  (paired 95 % interval 1.8-9.8; docs/results.md). On maps searched by the coarse first
  stage, a second round matches the images the first pose sees best (`second_round`).
- `accurate`: top-1, three network passes on the query rolled by -12 / 0 / 12 degrees,
  each followed by a pass on its 256 most matchable keypoints, the matches united (every
  accepted cell of every pass, merge "after"),
  LO-RANSAC with 100000 trials, refined: the best accuracy on the held-out validation
  scenes (docs/results.md), at about six times the network time of one pass.

A recipe is plain data (no JAX): `to_dict` / `from_dict` write and read it beside every
result, so any figure can be reproduced from its output folder. `resolved()` fills the
fields that follow others (the RANSAC budget, the refinement) with their values.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from typing import Any, Mapping, Optional

from a2gnn_jax.inference import merging
from a2gnn_jax.inference import pose as pose_lib

PRECISIONS = ("float32", "bfloat16")
MIN_INLIERS = 8           # the acceptance rule's default
MIN_INLIERS_MERGED = 10   # ... for merge "after" / "best" over several images
DEFAULT_MAX_POINTS = 1024  # points per side at most: the largest padding bucket
MIN_PRUNE_KEEP = 10        # model.MIN_POINTS_PER_SIDE: a pruned pass needs that many keypoints
MAX_QUERY_ROLLS = 12       # network passes per query at most (each costs a query-side pass)
RETRIEVALS = ("auto", "exhaustive", "coarse")
COARSE_ABOVE = 200         # "auto": the coarse first stage for maps of more database images
DEFAULT_COARSE_SHORTLIST = 10   # the default top-k: the colour order is kept as it is


def check_query_rolls(rolls_deg) -> tuple[float, ...]:
    """The roll angles as a tuple of distinct finite degrees in [-180, 180], at most
    MAX_QUERY_ROLLS of them (empty: one plain pass)."""
    try:
        rolls = tuple(float(angle) for angle in rolls_deg)
    except (TypeError, ValueError):
        raise ValueError(f"query rolls {rolls_deg!r}: expected angles in degrees") from None
    if (not all(math.isfinite(angle) and -180.0 <= angle <= 180.0 for angle in rolls)
            or len(set(rolls)) != len(rolls)):
        raise ValueError(f"query rolls {list(rolls_deg)}: expected distinct finite angles "
                         "in degrees within [-180, 180]")
    if len(rolls) > MAX_QUERY_ROLLS:
        raise ValueError(f"query rolls: {len(rolls)} angles, more than {MAX_QUERY_ROLLS} "
                         "(each is one more network pass per query)")
    return rolls


def check_prune_query(keep) -> int:
    """`keep` as an int: 0 (no pruning) or at least MIN_PRUNE_KEEP keypoints."""
    if (isinstance(keep, bool) or not isinstance(keep, (int, float)) or int(keep) != keep
            or not (keep == 0 or keep >= MIN_PRUNE_KEEP)):
        raise ValueError(f"query pruning keep={keep!r}: expected 0 (off) or an integer "
                         f">= {MIN_PRUNE_KEEP} (the model's minimum of points a side)")
    return int(keep)


@dataclasses.dataclass(frozen=True)
class InferenceRecipe:
    """How a query is localised once the network is trained.

    Attributes:
      name: the preset it started from ("" for a recipe built field by field).
      topk: database images matched per query whose matches are merged.
      merge: "after" (every accepted match of every image, merged by max score: the
        reference), "mutual" (the merged table's mutual best cells), "before" (points
        merged, then one matching; evaluation only) or "best" (the merged cells, their
        mutual best ones and each image's own solved apart, the pose with the most
        RANSAC inliers kept): `merging`.
      pose_solver: "ap3p" (OpenCV, the protocol), "colmap" (pycolmap's LO-RANSAC) or
        "poselib" (optional package): `pose.RansacSettings`.
      ransac_iterations: RANSAC trials; None: the solver's default (1000 for ap3p; 10000
        for the others, 100000 when several network passes are united).
      ransac_threshold: inlier threshold in normalised image units.
      ransac_seed: seed of the colmap / poselib sampling (ap3p takes 0 only).
      refine_pose: refine the RANSAC pose by guided matching (`refinement`); None: on
        with colmap / poselib, off with ap3p.
      query_rolls: test-time rolls of the query about its optical axis, in degrees;
        empty: one plain pass.
      prune_query: K > 0 adds after each pass one on the K query keypoints the pass
        finds most matchable (`pruning`); 0: off.
      match_threshold: outlier-classifier probability above which a pair is a match;
        None: the checkpoint's `match_threshold`; 0: every mutual-assignment pair.
      min_inliers: RANSAC inliers a pose needs to count as localised (`localize`);
        None: MIN_INLIERS, MIN_INLIERS_MERGED for merge "after" / "best" over several
        images. evaluate.py scores every pose, as the protocol does, and records this.
      min_inlier_ratio: inliers / matches a pose needs to count as localised.
      max_position_uncertainty: `localize` refuses a pose whose camera centre its RANSAC
        inliers pin down to worse than this fraction of its distance to the scene (the
        centre's standard error, `inference.uncertainty`; 0.01: 1 %); None: off, the pose
        is kept (and named in a warning above `uncertainty.UNCERTAIN_POSITION`).
        evaluate.py scores every pose, as the protocol does, and refuses the flag.
      precision: dtype of the network's matmul inputs ("float32": the parity path).
      max_points: points per side at most (more are subsampled).
      retrieval: how `localize` finds a query's database images without pairs or prior
        poses: "exhaustive" (the network matches every database image, the `topk` with
        the most accepted matches kept), "coarse" (the colour first stage,
        `inference.coarse`, shortlists `coarse_shortlist` images, the network ranks
        those) or "auto" (coarse for maps of more than COARSE_ABOVE database images).
      coarse_shortlist: database images the coarse first stage keeps for the network.
      second_round: after the coarse first stage's pose (accepted or not), match the
        `topk` database images that pose sees best and solve again, keeping the second
        pose when it is accepted (`inference.second_round`; coarse retrieval only).
    """

    name: str = ""
    topk: int = 1
    merge: str = "after"
    pose_solver: str = "ap3p"
    ransac_iterations: Optional[int] = None
    ransac_threshold: float = pose_lib.PROTOCOL_RANSAC.threshold
    ransac_seed: int = pose_lib.COLMAP_SEED
    refine_pose: Optional[bool] = None
    query_rolls: tuple[float, ...] = ()
    prune_query: int = 0
    match_threshold: Optional[float] = None
    min_inliers: Optional[int] = None
    min_inlier_ratio: float = 0.0
    max_position_uncertainty: Optional[float] = None
    precision: str = "float32"
    max_points: int = DEFAULT_MAX_POINTS
    retrieval: str = "auto"
    coarse_shortlist: int = DEFAULT_COARSE_SHORTLIST
    second_round: bool = False

    def __post_init__(self):
        where = f"recipe {self.name or '(unnamed)'}"
        try:
            object.__setattr__(self, "query_rolls", check_query_rolls(self.query_rolls))
            check_prune_query(self.prune_query)
        except ValueError as error:
            raise ValueError(f"{where}: {error}") from None

        def need(ok: bool, field: str, expected: str) -> None:
            if not ok:
                raise ValueError(f"{where}: {field}={getattr(self, field)!r}: expected {expected}")

        def is_int(value) -> bool:
            return isinstance(value, int) and not isinstance(value, bool)

        need(is_int(self.topk) and self.topk >= 1, "topk", "an integer >= 1")
        merging.check_merge(self.merge, f"{where}: merge")
        need(self.pose_solver in pose_lib.METHODS, "pose_solver", f"one of {pose_lib.METHODS}")
        need(self.ransac_iterations is None or (is_int(self.ransac_iterations)
                                                and self.ransac_iterations >= 1),
             "ransac_iterations", "None or an integer >= 1")
        need(math.isfinite(self.ransac_threshold) and self.ransac_threshold > 0,
             "ransac_threshold", "a finite number > 0")
        need(self.refine_pose in (None, True, False), "refine_pose", "None, true or false")
        need(self.match_threshold is None or (math.isfinite(self.match_threshold)
                                              and 0.0 <= self.match_threshold < 1.0),
             "match_threshold", "None or a probability in [0, 1)")
        need(self.min_inliers is None or (is_int(self.min_inliers) and self.min_inliers >= 1),
             "min_inliers", "None or an integer >= 1")
        need(math.isfinite(self.min_inlier_ratio) and 0.0 <= self.min_inlier_ratio <= 1.0,
             "min_inlier_ratio", "a ratio in [0, 1]")
        need(self.max_position_uncertainty is None
             or (isinstance(self.max_position_uncertainty, (int, float))
                 and not isinstance(self.max_position_uncertainty, bool)
                 and math.isfinite(self.max_position_uncertainty)
                 and self.max_position_uncertainty > 0),
             "max_position_uncertainty", "None or a finite fraction > 0 (0.01: 1 %)")
        need(self.precision in PRECISIONS, "precision", f"one of {PRECISIONS}")
        need(is_int(self.max_points) and 1 <= self.max_points <= DEFAULT_MAX_POINTS,
             "max_points", f"an integer in [1, {DEFAULT_MAX_POINTS}]")
        need(self.retrieval in RETRIEVALS, "retrieval", f"one of {RETRIEVALS}")
        need(is_int(self.coarse_shortlist) and self.coarse_shortlist >= 1, "coarse_shortlist",
             "an integer >= 1")
        need(isinstance(self.second_round, bool), "second_round", "true or false")
        if self.pose_solver == "poselib" and importlib.util.find_spec("poselib") is None:
            raise ValueError(f"{where}: pose_solver='poselib' needs the optional package "
                             "poselib, which is not installed (pip install poselib; or "
                             "pose_solver 'colmap', the same LO-RANSAC)")
        self.ransac()     # a seed the solver cannot take is refused here

    # ------------------------------------------------------------------ derived settings
    @property
    def united_passes(self) -> bool:
        """Whether the matches unite several network passes (rolls or pruning)."""
        return bool(self.query_rolls) or self.prune_query > 0

    def ransac(self) -> pose_lib.RansacSettings:
        """The `pose.RansacSettings` of the solver fields."""
        settings = pose_lib.RansacSettings.for_method(self.pose_solver, self.ransac_iterations,
                                                      self.united_passes)
        try:
            return dataclasses.replace(settings, threshold=self.ransac_threshold,
                                       seed=self.ransac_seed)
        except ValueError as error:
            raise ValueError(f"recipe {self.name or '(unnamed)'}: {error}") from None

    @property
    def refines(self) -> bool:
        """Whether poses are refined by guided matching (`refine_pose`, or its default)."""
        return self.refine_pose if self.refine_pose is not None else self.pose_solver != "ap3p"

    def retrieval_for(self, num_images: int) -> str:
        """"exhaustive" or "coarse": how a map of `num_images` database images is searched
        (`retrieval`; "auto" is coarse above COARSE_ABOVE images)."""
        if self.retrieval == "auto":
            return "coarse" if num_images > COARSE_ABOVE else "exhaustive"
        return self.retrieval

    def needed_inliers(self, num_images: int) -> int:
        """The RANSAC inliers a pose solved on `num_images` database images needs."""
        if self.min_inliers is not None:
            return self.min_inliers
        several = num_images > 1 and self.merge in ("after", merging.BEST)
        return MIN_INLIERS_MERGED if several else MIN_INLIERS

    def rejects(self, num_inliers: int, num_matches: int, num_images: int) -> str:
        """Why a RANSAC pose is not accepted as a localisation ("" when it is)."""
        needed = self.needed_inliers(num_images)
        if num_inliers < needed:
            return (f"pose not accepted: {num_inliers} RANSAC inliers, fewer than "
                    f"--min-inliers {needed}")
        ratio = num_inliers / max(num_matches, 1)
        if ratio < self.min_inlier_ratio:
            return (f"pose not accepted: inlier ratio {ratio:.3f} ({num_inliers} / "
                    f"{num_matches}), below --min-inlier-ratio {self.min_inlier_ratio:g}")
        return ""

    def rejects_uncertain(self, relative_centre_std: float) -> str:
        """Why an accepted pose whose camera centre is uncertain by `relative_centre_std`
        of its distance to the scene (`PoseUncertainty.relative_centre_std`) is refused
        after all ("" when it is kept: the rule is off, or the centre is pinned down)."""
        limit = self.max_position_uncertainty
        if limit is None or relative_centre_std <= limit:
            return ""
        return (f"pose not accepted: its position is uncertain by {relative_centre_std:.2%} "
                f"of its distance to the scene, above --max-position-uncertainty {limit:g}")

    def resolved(self) -> "InferenceRecipe":
        """The same recipe with the fields that follow others written out (the RANSAC
        budget and the refinement): what results files record."""
        return dataclasses.replace(self, ransac_iterations=self.ransac().iterations,
                                   refine_pose=self.refines)

    # ------------------------------------------------------------------------ as data
    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["query_rolls"] = list(self.query_rolls)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "recipe") -> "InferenceRecipe":
        """A recipe from `to_dict`'s mapping; unknown fields are refused, naming `where`."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: expected a mapping of recipe fields, got "
                             f"{type(data).__name__}")
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown recipe field(s) {unknown}; known: {sorted(known)}")
        values = dict(data)
        if "query_rolls" in values:
            values["query_rolls"] = tuple(values["query_rolls"] or ())
        return cls(**values)


# The presets leave the RANSAC budget and the refinement to follow the solver and the
# passes (`resolved()` writes them out): `--recipe default --query-rolls -12 0 12` then
# gets the 100000 trials united passes need, `--pose-solver ap3p` the protocol unrefined.
RECIPES: dict[str, InferenceRecipe] = {
    "reference": InferenceRecipe(name="reference", topk=1, merge="after", pose_solver="ap3p"),
    "default": InferenceRecipe(name="default", topk=10, merge=merging.BEST, pose_solver="colmap",
                               second_round=True),
    "accurate": InferenceRecipe(name="accurate", topk=1, merge="after", pose_solver="colmap",
                                query_rolls=(-12.0, 0.0, 12.0), prune_query=256),
}


def get_recipe(name: str, **overrides) -> InferenceRecipe:
    """The preset `name` with `overrides` (recipe fields) replaced; None values are left
    to the preset."""
    if name not in RECIPES:
        raise ValueError(f"recipe {name!r}: expected one of {', '.join(sorted(RECIPES))}")
    changes = {key: value for key, value in overrides.items() if value is not None}
    return dataclasses.replace(RECIPES[name], **changes)
