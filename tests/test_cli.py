"""The one top-level handler (a2gnn_jax/cli.py) on every tool: a bad input ends with one
`error:` line naming the file and exit status 2; `--debug` or A2GNN_DEBUG=1 lets the
exception (and its traceback) through."""
from __future__ import annotations

import importlib
import importlib.util

import pytest

from a2gnn_jax import cli
from conftest import REPO_ROOT


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _module(name: str):
    return _script(name) if name in ("evaluate", "train") else importlib.import_module(name)


# tool -> arguments naming the missing file MISSING (replaced by a path under tmp_path).
TOOLS = {
    "evaluate": ["--data", "MISSING", "--oracle", "--out", "OUT"],
    "train": ["--config", "MISSING", "--workdir", "OUT"],
    "a2gnn_jax.convert": ["MISSING", "OUT"],
    "a2gnn_jax.parity": ["--checkpoint", "MISSING", "--fixtures", "OUT"],
    "a2gnn_jax.localize": ["--map", "OUT", "--queries", "q.jpg", "--checkpoint", "MISSING",
                           "--out", "OUT/poses.txt"],
    "a2gnn_jax.prepare": ["colmap", "--model", "MISSING", "--images", "OUT",
                          "--out", "OUT/prepared"],
    "a2gnn_jax.bench": ["--config", "MISSING"],
    "a2gnn_jax.map.__main__": ["view", "--map", "MISSING", "--out", "OUT/top.png"],
}


def _argv(tool, tmp_path):
    (tmp_path / "out").mkdir(exist_ok=True)
    missing = str(tmp_path / "missing_input")
    return [missing if a == "MISSING" else a.replace("OUT", str(tmp_path / "out"))
            for a in TOOLS[tool]], missing


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_every_tool_reports_a_missing_file_in_one_line_with_exit_2(tool, tmp_path, capsys,
                                                                    monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    argv, missing = _argv(tool, tmp_path)

    assert _module(tool).main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert missing in err and "Traceback" not in err


@pytest.mark.parametrize("tool", ["a2gnn_jax.convert", "evaluate"])
def test_debug_flag_or_environment_shows_the_exception(tool, tmp_path, monkeypatch):
    argv, _ = _argv(tool, tmp_path)
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    with pytest.raises((ValueError, OSError)):
        _module(tool).main(argv + ["--debug"])
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises((ValueError, OSError)):
        _module(tool).main(argv)


def test_a_bug_is_not_dressed_as_bad_input():
    @cli.tool
    def main(argv):
        raise KeyError("a bug")

    with pytest.raises(KeyError):
        main([])


def test_os_error_without_the_file_in_its_text_gets_it():
    error = FileNotFoundError(2, "No such file or directory", "/x/y.npz")
    assert cli.error_line(error) == "error: [Errno 2] No such file or directory: '/x/y.npz'"
    assert cli.error_line(PermissionError("denied")) == "error: denied"


def test_every_console_script_is_a_tool_main():
    """pyproject's [project.scripts]: each names a module's `main`, wrapped by `cli.tool`
    (the one handler), and the repository's train.py / evaluate.py run the same mains."""
    import tomllib
    scripts = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"a2gnn-evaluate", "a2gnn-train", "a2gnn-localize", "a2gnn-map",
            "a2gnn-prepare", "a2gnn-convert"} <= set(scripts)
    for name, target in scripts.items():
        module_name, function = target.split(":")
        main = getattr(importlib.import_module(module_name), function)
        assert callable(main) and hasattr(main, "__wrapped__"), name   # functools.wraps
    assert _script("train").main is importlib.import_module("a2gnn_jax.train").main
    assert _script("evaluate").parse_args is importlib.import_module(
        "a2gnn_jax.evaluate").parse_args


def test_a_broken_model_yaml_is_one_error_line(tmp_path, capsys):
    """YAML's parser error spans several lines (the offending text, a caret): the handler
    prints one, still naming the file."""
    import shutil
    checkpoint = tmp_path / "ckpt"
    shutil.copytree(REPO_ROOT / "weights" / "a2gnn", checkpoint)
    (checkpoint / "model.yaml").write_text("feature_dim: [\n")
    assert _module("evaluate").main(["--checkpoint", str(checkpoint), "--data", "demo",
                                     "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "model.yaml" in err
