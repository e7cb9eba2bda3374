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
import math
import os
import sys
import zipfile
from typing import Callable, Optional, Sequence

import yaml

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


def add_ransac_arguments(parser: argparse.ArgumentParser, default_method: str) -> None:
    """`--pose-solver`, `--ransac-iterations`, `--ransac-seed` (read back with
    `ransac_settings`) and `--refine-pose` (`refinement_settings`)."""
    from a2gnn_jax import pose    # deferred: OpenCV
    parser.add_argument("--pose-solver", choices=pose.METHODS, default=default_method,
                        help="PnP-RANSAC: ap3p (OpenCV, the reference's evaluation "
                             "protocol), colmap (pycolmap's LO-RANSAC, as hloc) or poselib "
                             "(optional package) (default: %(default)s)")
    parser.add_argument("--ransac-iterations", type=positive_int, default=None,
                        help="RANSAC trials (default: 1000 for ap3p, the protocol; 10000 for "
                             "colmap and poselib, 100000 when --query-rolls or --prune-query "
                             "unite several passes' matches)")
    parser.add_argument("--ransac-seed", type=seed, default=pose.COLMAP_SEED,
                        help="seed of the colmap / poselib sampling (default %(default)s; "
                             "another one shows how much a figure owes to the draw)")
    add_refinement_argument(parser)


def ransac_settings(args: argparse.Namespace, united_passes: bool = False):
    """The `pose.RansacSettings` of the `add_ransac_arguments` flags; `united_passes`: the
    matches unite several network passes (`pose.RansacSettings.for_method`)."""
    from a2gnn_jax import pose
    settings = pose.RansacSettings.for_method(args.pose_solver, args.ransac_iterations,
                                              united_passes)
    return dataclasses.replace(settings, seed=args.ransac_seed)


def add_refinement_argument(parser: argparse.ArgumentParser) -> None:
    """`--refine-pose` / `--no-refine-pose` (read back with `refinement_settings`)."""
    parser.add_argument("--refine-pose", action=argparse.BooleanOptionalAction, default=None,
                        help="refine each RANSAC pose by guided matching: the 3D points it "
                             "projects next to a keypoint, solved again at a shrinking radius "
                             "(default: on with --pose-solver colmap / poselib, off with ap3p, "
                             "the protocol)")


def refinement_settings(args: argparse.Namespace):
    """The `refinement.GuidedRefinement` of `--refine-pose`, or None (no refinement). Unset,
    it follows `--pose-solver` (a tool without that flag solves with colmap)."""
    from a2gnn_jax import refinement
    method = getattr(args, "pose_solver", "colmap")
    refine = args.refine_pose if args.refine_pose is not None else method != "ap3p"
    return refinement.GuidedRefinement() if refine else None


def check_ransac_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses, at parse time, flags that `ransac_settings` cannot combine (a seed for
    OpenCV's AP3P)."""
    try:
        ransac_settings(args)
    except ValueError as error:
        parser.error(f"--ransac-seed: {error}")


class _QueryRolls(argparse.Action):
    """Stores the angles, checked as `NetworkMatcher` checks them, at parse time (before
    a tool creates its output)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from a2gnn_jax.evaluation.matchers import check_query_rolls   # deferred: JAX
        try:
            setattr(namespace, self.dest, list(check_query_rolls(values)))
        except ValueError as error:
            parser.error(f"{option_string}: {error}")


def add_query_rolls_argument(parser: argparse.ArgumentParser,
                             default: Sequence[float] = ()) -> None:
    """`--query-rolls DEG [DEG ...]`: the network's test-time rolls of the query
    (`evaluation.NetworkMatcher`'s `query_rolls_deg`); `--query-rolls` alone: none."""
    shown = " ".join(f"{angle:g}" for angle in default) or "none, one plain pass"
    parser.add_argument("--query-rolls", type=finite_float, nargs="*", default=list(default),
                        action=_QueryRolls, metavar="DEG",
                        help="test-time augmentation: run the network once per angle on the "
                             "query rolled about its optical axis by it and keep the union "
                             f"of the matches (default: {shown})")


def prune_query_keep(text: str) -> int:
    """argparse type of `--prune-query`: 0 (off) or a keypoint count the model can run."""
    from a2gnn_jax.pruning import check_keep   # deferred: JAX
    try:
        return check_keep(int(text))
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_prune_query_argument(parser: argparse.ArgumentParser, default: int = 0) -> None:
    """`--prune-query K`: after each network pass, one more on the K query keypoints it
    finds most matchable, united with it (`evaluation.NetworkMatcher`'s `prune_query`)."""
    parser.add_argument("--prune-query", type=prune_query_keep, default=default, metavar="K",
                        help="test-time pruning: after each pass, match again on the K query "
                             "keypoints whose transport-plan column lies most outside the "
                             "dustbin, and keep the union of the matches (0: off; default "
                             f"{default or 'off'})")


def debug_requested(argv: Sequence[str]) -> bool:
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def error_line(error: BaseException) -> str:
    """The one line shown for a bad input: the message, plus the file where it lacks it."""
    message = str(error) or type(error).__name__
    filename = getattr(error, "filename", None)
    if isinstance(error, OSError) and filename and str(filename) not in message:
        message = f"{filename}: {message}"
    return f"error: {message}"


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
