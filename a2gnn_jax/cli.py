"""What every command-line tool shares: argument types and the one top-level error handler.

`@tool` wraps a tool's `main(argv) -> int`: a bad input (a missing or unreadable file, a
bad value, a config, sample or checkpoint error, a corrupt archive) ends the run with one
line `error: <message>` naming the file, and exit status 2; `--debug` on the command line
or the environment variable `A2GNN_DEBUG=1` lets the exception through with its
traceback. Anything else (a bug) always shows its traceback.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import subprocess
import sys
import zipfile
from typing import Callable, Optional, Sequence

import yaml

from a2gnn_jax.inference import merging
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.inference import recipe as recipe_lib

DEBUG_FLAG = "--debug"
DEBUG_ENV = "A2GNN_DEBUG"
BAD_INPUT_EXIT = 2
# What bad input raises: our own errors are ValueErrors (ConfigError, BadSampleError,
# CheckpointError, ...); files give OSError; archives and YAML their own kinds.
BAD_INPUT_ERRORS = (ValueError, OSError, zipfile.BadZipFile, yaml.YAMLError)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return value


def seed(text: str) -> int:
    """argparse type: a random seed, an integer in [0, 2**32) (numpy's legacy generator)."""
    value = int(text)
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32), got {value}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite number (no nan / inf)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def unit_interval(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    value = finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def add_recipe_arguments(parser: argparse.ArgumentParser, default_recipe: str,
                         topk_nargs: Optional[str] = None) -> None:
    """`--recipe NAME` and one flag per recipe field that overrides it (read back with
    `recipe_from_args`). Every field flag defaults to None: the recipe's value.
    `topk_nargs`: "+" lets --topk take several values (evaluate.py runs each)."""
    parser.add_argument("--recipe", choices=sorted(recipe_lib.RECIPES), default=default_recipe,
                        help="the named test-time recipe (a2gnn_jax/inference/recipe.py): "
                             "reference (the papers' evaluation), default (what localize "
                             "does), accurate (query rolls, pruning, LO-RANSAC 100000 trials, "
                             "refinement); each flag below overrides one of its fields "
                             "(default: %(default)s)")
    parser.add_argument("--topk", type=positive_int, default=None, nargs=topk_nargs,
                        help="database images matched per query whose matches are merged "
                             "(default: the recipe's)")
    parser.add_argument("--merge", choices=merging.MERGES, default=None,
                        help="after: every accepted match of the top-k images, merged by max "
                             "score (the reference); mutual: only the merged table's mutual "
                             "best cells (one-to-one across the images); before: points "
                             "merged, then one matching (evaluation only); best: the merged "
                             "matches, their mutual best ones and each image's own solved "
                             "apart, the pose with the most RANSAC inliers kept (default: the "
                             "recipe's)")
    parser.add_argument("--pose-solver", choices=pose_lib.METHODS, default=None,
                        help="PnP-RANSAC: ap3p (OpenCV, the reference's evaluation "
                             "protocol), colmap (pycolmap's LO-RANSAC, as hloc) or poselib "
                             "(optional package) (default: the recipe's)")
    parser.add_argument("--ransac-iterations", type=positive_int, default=None,
                        help="RANSAC trials (default: the recipe's, else 1000 for ap3p, the "
                             "protocol; 10000 for colmap and poselib, 100000 when "
                             "--query-rolls or --prune-query unite several passes' matches)")
    parser.add_argument("--ransac-seed", type=seed, default=None,
                        help="seed of the colmap / poselib sampling (default 0; another one "
                             "shows how much a figure owes to the draw)")
    add_refinement_argument(parser)
    add_query_rolls_argument(parser, None)
    add_prune_query_argument(parser, None)
    parser.add_argument("--match-threshold", "--or-threshold", dest="match_threshold",
                        type=unit_interval, default=None,
                        help="outlier-classifier probability above which a pair is a match "
                             "(default: the checkpoint's model.match_threshold; 0: every "
                             "pair of the mutual assignment, the papers' 'no outlier "
                             "rejection')")
    parser.add_argument("--min-inliers", type=positive_int, default=None,
                        help="RANSAC inliers a pose needs to be reported as localised "
                             "(default: 8; 10 with --merge after or best over several "
                             "images, whose wrong poses gather more chance inliers)")
    parser.add_argument("--min-inlier-ratio", type=unit_interval, default=None,
                        help="inliers / matches a pose needs to be reported as localised "
                             "(default: 0, off)")
    parser.add_argument("--max-position-uncertainty", type=positive_float, default=None,
                        help="localize: refuse a pose whose camera centre its RANSAC inliers "
                             "pin down to worse than this fraction of its distance to the "
                             "scene (the centre's standard error; 0.01: 1 %%); most often a "
                             "photo of unknown focal length (default: off, such poses are "
                             "kept and named in a warning)")
    parser.add_argument("--precision", choices=recipe_lib.PRECISIONS, default=None,
                        help="dtype of the network's matmul inputs (model.compute_dtype; "
                             "default float32, the parity path)")
    parser.add_argument("--max-points", type=positive_int, default=None,
                        help="points per side at most; more are subsampled at random "
                             "(default: 1024, the largest padding bucket)")
    parser.add_argument("--retrieval", choices=recipe_lib.RETRIEVALS, default=None,
                        help="localize without --pairs / --prior-poses: exhaustive (the "
                             "network matches every database image), coarse (a colour "
                             "first stage shortlists --coarse-shortlist images for the "
                             "network) or auto (coarse above "
                             f"{recipe_lib.COARSE_ABOVE} database images) (default: the "
                             "recipe's, auto; evaluation uses its dataset's retrieval)")
    parser.add_argument("--coarse-shortlist", type=positive_int, default=None,
                        help="database images the coarse first stage keeps for the network "
                             f"(default: {recipe_lib.DEFAULT_COARSE_SHORTLIST})")
    parser.add_argument("--second-round", action=argparse.BooleanOptionalAction, default=None,
                        help="with the coarse first stage: match the --topk database images "
                             "the first pose (accepted or not) sees best and solve again "
                             "(default: the recipe's; on in the default recipe)")


# Every recipe field has a flag `--<field with dashes>` whose argparse destination is the
# field itself (`add_recipe_arguments`), but its name and the RANSAC threshold (the
# protocol's, 0.001 in normalised units).
RECIPE_FLAGS = {field.name: "--" + field.name.replace("_", "-")
                for field in dataclasses.fields(recipe_lib.InferenceRecipe)
                if field.name not in ("name", "ransac_threshold")}


def recipe_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The `InferenceRecipe` of `--recipe` with the flags given (`add_recipe_arguments`);
    a combination the recipe refuses (a seed for AP3P, too many points) is a parse error.
    A --topk of several values (evaluate.py) keeps the first in the recipe."""
    overrides = {field: getattr(args, field, None) for field in RECIPE_FLAGS}
    if isinstance(overrides["topk"], list):
        overrides["topk"] = overrides["topk"][0]
    if overrides["query_rolls"] is not None:
        overrides["query_rolls"] = tuple(overrides["query_rolls"])
    try:
        return recipe_lib.get_recipe(args.recipe, **overrides)
    except ValueError as error:
        given = [flag for field, flag in RECIPE_FLAGS.items()
                 if overrides.get(field) is not None and _names_field(str(error), field)]
        parser.error(f"{' '.join(given) or '--recipe ' + args.recipe}: {error}")


def _names_field(message: str, field: str) -> bool:
    """Whether a recipe error is about `field` (its name, or its words, or the solver's
    own name of it: RansacSettings' seed / iterations)."""
    words = field.replace("_", " ")
    solver_name = {"ransac_seed": "seed=", "ransac_iterations": "iterations="}.get(field, "\0")
    return field in message or words in message or solver_name in message


def add_refinement_argument(parser: argparse.ArgumentParser) -> None:
    """`--refine-pose` / `--no-refine-pose` (None when neither is given)."""
    parser.add_argument("--refine-pose", action=argparse.BooleanOptionalAction, default=None,
                        help="refine each RANSAC pose by guided matching: the 3D points it "
                             "projects next to a keypoint, solved again at a shrinking radius "
                             "(default: the recipe's; on with --pose-solver colmap / poselib, "
                             "off with ap3p, the protocol)")


def refinement_settings(args: argparse.Namespace):
    """The `refinement.GuidedRefinement` of `--refine-pose`, or None (no refinement), for
    tools without a recipe; unset, it follows `--pose-solver` (colmap when absent)."""
    from a2gnn_jax.inference import refinement
    method = getattr(args, "pose_solver", None) or "colmap"
    refine = args.refine_pose if args.refine_pose is not None else method != "ap3p"
    return refinement.GuidedRefinement() if refine else None


class _QueryRolls(argparse.Action):
    """Stores the angles, checked as `NetworkMatcher` checks them, at parse time (before
    a tool creates its output)."""

    def __call__(self, parser, namespace, values, option_string=None):
        try:
            setattr(namespace, self.dest, list(recipe_lib.check_query_rolls(values)))
        except ValueError as error:
            parser.error(f"{option_string}: {error}")


def add_query_rolls_argument(parser: argparse.ArgumentParser,
                             default: Optional[Sequence[float]] = ()) -> None:
    """`--query-rolls DEG [DEG ...]`: the network's test-time rolls of the query
    (`evaluation.NetworkMatcher`'s `query_rolls_deg`); `--query-rolls` alone: none.
    `default` None: unset (a recipe's)."""
    shown = ("the recipe's" if default is None else
             " ".join(f"{angle:g}" for angle in default) or "none, one plain pass")
    parser.add_argument("--query-rolls", type=finite_float, nargs="*",
                        default=None if default is None else list(default),
                        action=_QueryRolls, metavar="DEG",
                        help="test-time augmentation: run the network once per angle on the "
                             "query rolled about its optical axis by it and keep the union "
                             f"of the matches (default: {shown})")


def prune_query_keep(text: str) -> int:
    """argparse type of `--prune-query`: 0 (off) or a keypoint count the model can run."""
    try:
        return recipe_lib.check_prune_query(int(text))
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_prune_query_argument(parser: argparse.ArgumentParser,
                             default: Optional[int] = 0) -> None:
    """`--prune-query K`: after each network pass, one more on the K query keypoints it
    finds most matchable, united with it (`evaluation.NetworkMatcher`'s `prune_query`)."""
    parser.add_argument("--prune-query", type=prune_query_keep, default=default, metavar="K",
                        help="test-time pruning: after each pass, match again on the K query "
                             "keypoints whose transport-plan column lies most outside the "
                             "dustbin, and keep the union of the matches (0: off; default "
                             f"{'the recipe' if default is None else default or 'off'})")


def run_worker_process(module: str, spec: dict, result_prefix: str, failure: str) -> dict:
    """Runs `python -m MODULE --worker JSON` on `spec` in a fresh process (its own memory
    and compilations) and returns the JSON of the last stdout line starting with
    `result_prefix`. A bad input (the worker exits BAD_INPUT_EXIT after printing its one
    error line) exits the same way; any other failure raises RuntimeError("`failure`
    failed with exit code N (its stderr is above)")."""
    command = [sys.executable, "-m", module, "--worker", json.dumps(spec)]
    completed = subprocess.run(command, stdout=subprocess.PIPE, text=True)
    lines = [line for line in completed.stdout.splitlines() if line.startswith(result_prefix)]
    if completed.returncode == BAD_INPUT_EXIT:
        raise SystemExit(BAD_INPUT_EXIT)
    if completed.returncode != 0 or not lines:
        raise RuntimeError(f"{failure} failed with exit code {completed.returncode} (its "
                           "stderr is above)")
    return json.loads(lines[-1][len(result_prefix):])


def debug_requested(argv: Sequence[str]) -> bool:
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def error_line(error: BaseException) -> str:
    """The one line shown for a bad input: the message, plus the file where it lacks it."""
    message = str(error) or type(error).__name__
    filename = getattr(error, "filename", None)
    if isinstance(error, OSError) and filename and str(filename) not in message:
        message = f"{filename}: {message}"
    # One line, whatever the library wrote (YAML's and pybind's messages span several).
    return "error: " + " ".join(message.split())


def tool(main: Callable[[Optional[Sequence[str]]], int]) -> Callable[[Optional[Sequence[str]]], int]:
    """Decorates a tool's `main(argv)` with the one top-level handler (see the module doc)."""

    @functools.wraps(main)
    def run(argv: Optional[Sequence[str]] = None) -> int:
        argv = list(sys.argv[1:] if argv is None else argv)
        debug = debug_requested(argv)
        argv = [arg for arg in argv if arg != DEBUG_FLAG]
        try:
            return main(argv)
        except BAD_INPUT_ERRORS as error:
            if debug:
                raise
            print(error_line(error), file=sys.stderr)
            return BAD_INPUT_EXIT

    return run
