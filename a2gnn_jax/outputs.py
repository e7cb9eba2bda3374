"""What a tool may write over or delete, and how it replaces its outputs.

Rules (every command line tool that writes a folder or a file follows them):

- A tool replaces a folder only when the folder is recognisably its own output: it holds
  the ownership marker `MARKER` (a JSON file naming the tool and every entry it wrote)
  and nothing the marker does not list, or (outputs written before the marker existed)
  it holds only entries of the tool's `Layout`, the layout's required ones among them.
  A folder holding anything else (the user's files, photos, another tool's output) is
  never replaced, with or without `--overwrite`; the refusal names the entry in the way.
- An output is never the same as, inside, or around one of the tool's inputs (a photo
  folder, a model, a source checkpoint): `--out P` with `--images P/images` is refused.
- A replacement is staged: the new output is written in a hidden sibling folder
  (`.NAME.a2gnn-staging-XXXX`, with `STAGING_MARKER` naming the run) and renamed into
  place only once complete; the previous output is moved aside first
  (`.NAME.a2gnn-old-XXXX`) and deleted after. A run killed on the way leaves such a
  folder; the next run of any tool on that output removes it (or, when the old output
  was moved aside but the new one not yet in place, puts the old one back) when the run
  that made it is gone, and reports it otherwise.
- A work folder is deleted only if the tool made it; of a folder it was given, it
  removes only the entries it wrote there.
- A single file (a plot, a map file in a folder) is replaced only with `--overwrite` and
  only when it is of the kind the tool writes (an image of the suffix's format, a map
  file); it is written to a hidden temporary sibling and renamed into place.

Plain Python and pathlib only (no JAX): the checks run before any heavy import.

Its length is the rules' own: every tool's output checks in one module, so no tool
keeps a weaker copy of them.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import json
import os
import pathlib
import shutil
import socket
import tempfile
import time
from typing import Callable, Iterable, Iterator, Mapping, Optional, Sequence, Union

MARKER = ".a2gnn_output.json"
STAGING_MARKER = ".a2gnn_staging.json"
MARKER_FORMAT = 1
STAGING = "a2gnn-staging"
RETIRED = "a2gnn-old"

# Layout values: a file; a folder whose content the tool writes wholesale (e.g. orbax's
# parameter tree); or a nested mapping for a folder of known entries.
FILE = "file"
ANY = "any"
LayoutEntries = Mapping[str, Union[str, "LayoutEntries"]]

PathLike = Union[str, os.PathLike]
# (flag, path) pairs, e.g. ("--images", Path("photos")).
Inputs = Sequence[tuple[str, Optional[PathLike]]]

# First bytes of the files a tool writes, by suffix (what `--overwrite` may replace).
IMAGE_SIGNATURES = {
    ".png": (b"\x89PNG\r\n\x1a\n",),
    ".jpg": (b"\xff\xd8\xff",),
    ".jpeg": (b"\xff\xd8\xff",),
    ".pdf": (b"%PDF",),
    ".svg": (b"<?xml", b"<svg"),
    ".eps": (b"%!PS",),
    ".ps": (b"%!PS",),
}


class OutputRefused(FileExistsError):
    """A path a tool will not write or replace; the message says why, in one line."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """The entries a tool writes into an output folder of its own.

    Attributes:
      entries: name or fnmatch pattern -> FILE, ANY or a nested mapping (a subfolder).
      required: names that must all be present for a folder without `MARKER` to count as
        an earlier output of the tool (a folder holding only `top_view.png` could be the
        user's).
    """

    entries: LayoutEntries
    required: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- paths
def _real(path: PathLike) -> pathlib.Path:
    return pathlib.Path(os.path.realpath(os.path.abspath(path)))


def relation(path: PathLike, other: PathLike) -> Optional[str]:
    """"is", "holds" or "is inside" when `path` is `other`, contains it or lies in it
    (symbolic links resolved), else None."""
    a, b = _real(path), _real(other)
    if a == b:
        return "is"
    if a in b.parents:
        return "holds"
    if b in a.parents:
        return "is inside"
    return None


def check_apart_from_inputs(path: PathLike, flag: str, inputs: Inputs,
                            relations: Iterable[str] = ("is", "holds", "is inside")) -> None:
    """Refuses an output `path` that is, holds or lies in one of the `inputs`.

    Raises:
      OutputRefused: naming both flags and paths.
    """
    relations = set(relations)
    for input_flag, input_path in inputs:
        if input_path is None:
            continue
        found = relation(path, input_path)
        if found in relations:
            raise OutputRefused(
                f"{flag} {path} {found} {input_flag} {input_path}; an output never is, "
                f"holds or sits inside an input, so --overwrite cannot help: choose a new "
                f"folder apart from it (e.g. beside {input_path})")


def _entries(folder: pathlib.Path) -> list[str]:
    """Every entry under `folder` (files, folders, links; links not followed) as relative
    POSIX paths, sorted; the marker itself left out."""
    found = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        base = pathlib.Path(root).relative_to(folder)
        for name in dirs + files:
            relative = (base / name).as_posix()
            if relative != MARKER:
                found.append(relative)
    return sorted(found)


def _listed(names: Sequence[str], shown: int = 3) -> str:
    text = ", ".join(names[:shown])
    return text + (f" (and {len(names) - shown} more)" if len(names) > shown else "")


def _layout_foreign(folder: pathlib.Path, entries: LayoutEntries, prefix: str = "") -> list[str]:
    """Entries of `folder` that `entries` does not describe (relative paths)."""
    foreign = []
    for child in sorted(folder.iterdir(), key=lambda p: p.name):
        if prefix == "" and child.name == MARKER:
            continue
        relative = f"{prefix}{child.name}"
        kind = next((value for pattern, value in entries.items()
                     if fnmatch.fnmatchcase(child.name, pattern)), None)
        if kind is None:
            foreign.append(relative)
        elif kind == FILE:
            if child.is_symlink() or not child.is_file():
                foreign.append(relative)
        elif kind == ANY:
            if child.is_symlink() or not child.is_dir():
                foreign.append(relative)
        elif child.is_symlink() or not child.is_dir():
            foreign.append(relative)
        else:
            foreign += _layout_foreign(child, kind, f"{relative}/")
    return foreign


# ----------------------------------------------------------------------------- the marker
def read_marker(folder: PathLike) -> Optional[dict]:
    """The ownership marker of `folder`, or None when it has none (or an unreadable one)."""
    path = pathlib.Path(folder) / MARKER
    try:
        marker = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if (not isinstance(marker, dict) or not isinstance(marker.get("tool"), str)
            or not isinstance(marker.get("entries"), list)):
        return None
    return marker


def write_marker(folder: PathLike, tool: str, entries: Optional[Iterable[str]] = None) -> None:
    """Records that `tool` wrote `entries` of `folder` (default: everything in it now)."""
    folder = pathlib.Path(folder)
    listed = sorted(set(_entries(folder) if entries is None else entries))
    text = json.dumps(dict(format=MARKER_FORMAT, tool=tool, entries=listed,
                           written=time.strftime("%Y-%m-%dT%H:%M:%S%z")), indent=1)
    staging = folder / f"{MARKER}.tmp"
    staging.write_text(text + "\n")
    os.replace(staging, folder / MARKER)


def record_files(folder: PathLike, tool: str, names: Iterable[str]) -> None:
    """Adds `names` to the entries `tool`'s marker in `folder` lists (for tools that write
    files into a folder that may hold other things)."""
    marker = read_marker(folder)
    known = set(marker["entries"]) if marker and marker["tool"] == tool else set()
    write_marker(folder, tool, known | set(names))


def owned_entries(folder: PathLike, tool: str) -> set[str]:
    """The entries of `folder` that `tool`'s marker lists (empty without one)."""
    marker = read_marker(folder)
    return set(marker["entries"]) if marker and marker["tool"] == tool else set()


def foreign_entries(folder: PathLike, tool: str, layout: Optional[Layout],
                    marker_lists_entries: bool = True) -> list[str]:
    """Entries of the existing folder `folder` that are not `tool`'s output.

    With `tool`'s marker: what it does not list (or, when the marker does not list the
    entries, what `layout` does not describe). Without: what `layout` does not describe,
    or every entry when a required one is missing (or there is no layout).

    Raises:
      OutputRefused: the marker names another tool.
    """
    folder = pathlib.Path(folder)
    marker = read_marker(folder)
    if marker is not None:
        if marker["tool"] != tool:
            raise OutputRefused(f"{folder} is an output of {marker['tool']}, not of {tool} "
                                f"({MARKER} says so); choose another folder")
        if not marker_lists_entries and layout is not None:
            return _layout_foreign(folder, layout.entries)
        listed = set(marker["entries"])
        # An entry "NAME/" lists the folder NAME with everything in it (what a later
        # command of the same product keeps there, e.g. `map finetune`'s folders).
        trees = tuple(entry for entry in listed if entry.endswith("/"))
        return [entry for entry in _entries(folder) if entry not in listed
                and not any(f"{entry}/".startswith(tree) for tree in trees)]
    everything = sorted(child.name for child in folder.iterdir())
    if layout is None or not everything:
        return everything
    if any(not (folder / name).exists() for name in layout.required):
        return everything
    return _layout_foreign(folder, layout.entries)


# ----------------------------------------------------------------------------- staging
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OSError, OverflowError, ValueError):
        return False
    return True


def _run_record(tool: str, target: pathlib.Path) -> dict:
    return dict(tool=tool, target=target.name, pid=os.getpid(), host=socket.gethostname(),
                started=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def _hidden_container(target: pathlib.Path, kind: str, tool: str) -> pathlib.Path:
    """A fresh hidden sibling of `target` holding `STAGING_MARKER`, for `kind` (STAGING or
    RETIRED)."""
    container = pathlib.Path(tempfile.mkdtemp(prefix=f".{target.name}.{kind}-",
                                              dir=target.parent))
    (container / STAGING_MARKER).write_text(json.dumps(_run_record(tool, target)) + "\n")
    return container


def clean_stale_staging(target: PathLike) -> list[str]:
    """Removes the staging folders that killed runs left beside `target`; returns notes.

    A folder `.NAME.a2gnn-staging-*` / `.NAME.a2gnn-old-*` whose `STAGING_MARKER` names a
    process of this host that has ended is removed; an old output that was moved aside
    while the new one never arrived is put back first. Those of running processes, of
    other hosts, and hidden `.NAME.*` folders without the marker (older versions' staging)
    are only reported.
    """
    target = pathlib.Path(target)
    parent = target.parent
    if not parent.is_dir():
        return []
    notes = []
    host = socket.gethostname()
    for sibling in sorted(parent.glob(f".{glob_escape(target.name)}.*")):
        if not sibling.is_dir() or sibling.is_symlink():
            continue
        try:
            record = json.loads((sibling / STAGING_MARKER).read_text())
            assert isinstance(record, dict) and record.get("target") == target.name
        except (OSError, ValueError, AssertionError):
            notes.append(f"note: {sibling} beside {target} may be left by an interrupted "
                         f"earlier run (it has no {STAGING_MARKER}); remove it if so")
            continue
        pid = record.get("pid")
        if record.get("host") == host and pid == os.getpid():
            continue                        # this run's own
        if record.get("host") != host or not isinstance(pid, int) or _pid_alive(pid):
            notes.append(f"note: {sibling} belongs to a {record.get('tool')} run (pid {pid} on "
                         f"{record.get('host')}) that may still be running; left in place")
            continue
        old = sibling / target.name
        if RETIRED in sibling.name and old.exists() and not os.path.lexists(target):
            os.rename(old, target)
            notes.append(f"note: put back {target}, moved aside by an interrupted "
                         f"{record.get('tool')} run (pid {pid})")
        shutil.rmtree(sibling)
        notes.append(f"note: removed {sibling}, left by an interrupted {record.get('tool')} "
                     f"run (pid {pid})")
    return notes


def glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


# ----------------------------------------------------------------------------- output folders
class OutputFolder:
    """An output folder a tool writes whole (replacing an earlier one of its own).

    `check()` before the work (cheap, refuses early), `with folder.staged() as path:`
    to write the new output into a hidden sibling and move it into place at the end.

    Args:
      path: the output folder.
      tool: the tool's name as shown to the user ("map build", "convert").
      flag: the command-line flag (or positional name) that gave `path`.
      inputs: (flag, path) of every input the output must stay apart from.
      overwrite: whether an earlier output of the tool may be replaced.
      layout: what the tool writes, to recognise outputs made before the marker existed.
      merge: the new output starts as a copy of the earlier one (a tool that adds to its
        output, e.g. one more scene of a dataset) instead of empty.
    """

    def __init__(self, path: PathLike, tool: str, *, flag: str, inputs: Inputs = (),
                 overwrite: bool = False, layout: Optional[Layout] = None,
                 merge: bool = False):
        self.path = pathlib.Path(path)
        self.tool, self.flag, self.inputs = tool, flag, tuple(inputs)
        self.overwrite, self.layout, self.merge = overwrite, layout, merge
        self.notes: list[str] = []

    def check(self) -> list[str]:
        """Refuses a path the tool may not write now; returns notes for the user (stale
        staging folders removed or left).

        Raises:
          OutputRefused: with the reason and the entry in the way.
        """
        path, flag, tool = self.path, self.flag, self.tool
        check_apart_from_inputs(path, flag, self.inputs)
        if os.path.lexists(path) and (path.is_symlink() or not path.is_dir()):
            kind = "a link" if path.is_symlink() else "a file"
            raise OutputRefused(f"{flag} {path} is {kind}, not a folder; {tool} writes a "
                                f"folder there: choose another path")
        notes = clean_stale_staging(path)
        self.notes += notes
        if not path.is_dir() or not any(path.iterdir()):
            return notes
        try:
            foreign = foreign_entries(path, tool, self.layout)
        except OutputRefused as error:
            raise OutputRefused(f"{flag} {error}") from None
        if foreign:
            raise OutputRefused(
                f"{flag} {path} holds {_listed(foreign)}, which {tool} did not write; "
                f"--overwrite replaces only a folder {tool} made, so choose a new or empty "
                f"folder (or move those files out)")
        if not self.overwrite:
            raise OutputRefused(f"{flag} {path} holds an earlier output of {tool}; pass "
                                f"--overwrite to replace it")
        return notes

    @contextlib.contextmanager
    def staged(self) -> Iterator[pathlib.Path]:
        """Yields an empty folder (a copy of the earlier output with `merge`) to write the
        new output into; on success it is checked again, marked and renamed into place
        (the earlier output removed after); on an error it is deleted."""
        self.check()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        container = _hidden_container(self.path, STAGING, self.tool)
        staging = container / self.path.name
        try:
            if self.merge and self.path.is_dir() and any(self.path.iterdir()):
                shutil.copytree(self.path, staging, symlinks=True)
                (staging / MARKER).unlink(missing_ok=True)
            else:
                staging.mkdir()
            yield staging
            self.check()            # nothing of the user's arrived meanwhile
            write_marker(staging, self.tool)
            _move_into_place(staging, self.path, self.tool)
        finally:
            shutil.rmtree(container, ignore_errors=True)


def _move_into_place(staging: pathlib.Path, target: pathlib.Path, tool: str) -> None:
    """Renames `staging` to `target`, an existing `target` moved aside first and deleted
    after (put back if the rename fails)."""
    if not os.path.lexists(target):
        os.rename(staging, target)
        return
    retired = _hidden_container(target, RETIRED, tool)
    os.rename(target, retired / target.name)
    try:
        os.rename(staging, target)
    except OSError:
        os.rename(retired / target.name, target)
        raise
    shutil.rmtree(retired, ignore_errors=True)


# ----------------------------------------------------------------------------- work folders
class WorkFolder:
    """A scratch folder for a run: made (and marked) by the tool, deleted by it only if it
    made it; an existing one is used only when empty or an earlier work folder of the tool
    (replaced with `overwrite`).

    Args: as `OutputFolder`; `layout` lists what the tool writes there (the marker of a
    work folder names the tool, not the entries: other libraries write them).
    """

    def __init__(self, path: PathLike, tool: str, *, flag: str, layout: Layout,
                 inputs: Inputs = (), overwrite: bool = False):
        self.path = pathlib.Path(path)
        self.tool, self.flag, self.inputs = tool, flag, tuple(inputs)
        self.overwrite, self.layout = overwrite, layout
        self.marker_tool = f"{tool} (work folder)"     # not mistaken for the tool's output
        self.created = False

    def check(self) -> None:
        """Raises OutputRefused when the folder may not be used (see the class doc)."""
        path, flag, tool = self.path, self.flag, self.tool
        check_apart_from_inputs(path, flag, self.inputs)
        if os.path.lexists(path) and (path.is_symlink() or not path.is_dir()):
            raise OutputRefused(f"{flag} {path} exists and is not a folder; choose another "
                                f"path for {tool}'s work folder")
        if not path.is_dir() or not any(path.iterdir()):
            return
        try:
            foreign = foreign_entries(path, self.marker_tool, self.layout,
                                      marker_lists_entries=False)
        except OutputRefused as error:
            raise OutputRefused(f"{flag} {error}") from None
        if foreign:
            raise OutputRefused(
                f"{flag} {path} holds {_listed(foreign)}, which {tool} did not write; its "
                f"work folder must be new or empty (--overwrite does not clear a folder "
                f"{tool} did not make): choose another {flag}")
        if not self.overwrite:
            raise OutputRefused(f"{flag} {path} holds an earlier work folder of {tool}; pass "
                                f"--overwrite to replace it")

    def create(self) -> pathlib.Path:
        """Checks, then makes the folder (or clears the tool's earlier one) and marks it."""
        self.check()
        if self.path.is_dir():
            self._remove_own_entries()
        else:
            self.path.mkdir(parents=True)
            self.created = True
        write_marker(self.path, self.marker_tool, [])
        return self.path

    def _remove_own_entries(self) -> list[str]:
        """Deletes what the tool wrote in the folder; returns what it left (not its own)."""
        if not self.path.is_dir():
            return []
        foreign = {entry.split("/")[0]
                   for entry in _layout_foreign(self.path, self.layout.entries)}
        left = []
        for child in sorted(self.path.iterdir()):
            if child.name == MARKER:
                continue
            if child.name in foreign:
                left.append(child.name)
            elif child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
        return left

    def remove(self) -> list[str]:
        """Deletes the tool's entries, and the folder if the tool made it and nothing
        else is there; returns notes on what was left."""
        left = self._remove_own_entries()
        (self.path / MARKER).unlink(missing_ok=True)
        if left:
            return [f"note: {self.flag} {self.path}: left {_listed(left)} in place (not "
                    f"written by {self.tool})"]
        if self.created:
            with contextlib.suppress(OSError):
                self.path.rmdir()
        return []


# ----------------------------------------------------------------------------- single files
def has_signature(path: PathLike, signatures: Sequence[bytes]) -> bool:
    """Whether the file starts with one of `signatures`."""
    with open(path, "rb") as stream:
        head = stream.read(max(len(s) for s in signatures))
    return any(head.startswith(signature) for signature in signatures)


def is_image_of_its_suffix(path: PathLike) -> bool:
    """Whether the file holds an image of the format its suffix names (`IMAGE_SIGNATURES`)."""
    signatures = IMAGE_SIGNATURES.get(pathlib.Path(path).suffix.lower())
    return bool(signatures) and has_signature(path, signatures)


def check_output_file(path: PathLike, tool: str, *, flag: str, overwrite: bool,
                      inputs: Inputs = (), kind: str = "image",
                      recognise: Callable[[pathlib.Path], bool] = is_image_of_its_suffix,
                      inside_inputs: Inputs = ()) -> pathlib.Path:
    """Refuses a file output the tool may not write: one of the `inputs`, a file inside one
    of the `inside_inputs` folders (e.g. a photo folder, where it would pass for a photo),
    a folder, an existing file without `overwrite`, and (even with it) an existing file
    `recognise` does not take for a `kind` the tool writes.

    Raises:
      OutputRefused: naming the flag, the path and the reason.
    """
    path = pathlib.Path(path)
    for input_flag, input_path in list(inputs) + list(inside_inputs):
        found = None if input_path is None else relation(path, input_path)
        if found == "is" or (found == "is inside" and (input_flag, input_path) in inside_inputs):
            raise OutputRefused(f"{flag} {path} {found} {input_flag} {input_path}; choose a "
                                f"path apart from the inputs")
    if path.is_dir():
        raise OutputRefused(f"{flag} {path} is a folder; give the file to write")
    if os.path.lexists(path):
        if not path.is_file() or not recognise(path):
            raise OutputRefused(f"{flag} {path} exists and is not an {kind} {tool} writes; "
                                f"--overwrite replaces only such a file, so choose another "
                                f"path")
        if not overwrite:
            raise OutputRefused(f"{flag} {path} exists; pass --overwrite to replace it")
    return path


def write_file_atomically(path: PathLike, write: Callable[[pathlib.Path], object]
                          ) -> pathlib.Path:
    """Calls `write(temporary)` for a hidden sibling of `path` with the same suffix, then
    renames it to `path` (a failed write leaves `path` as it was)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp",
                                       dir=path.parent)
    os.close(handle)
    try:
        write(pathlib.Path(staging))
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(staging, 0o666 & ~mask)      # mkstemp's file is private; outputs are not
        os.replace(staging, path)
    finally:
        if os.path.exists(staging):
            os.remove(staging)
    return path
