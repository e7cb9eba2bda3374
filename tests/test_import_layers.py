"""The package's imports run downward only (docs/architecture.md, "The code"): network ->
data -> inference -> applications, and no two modules import each other, directly or
around a circle. Read from the source (every `import`, the ones inside functions too),
not from what Python happened to load."""
from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "a2gnn_jax"
# The first name below the package -> its layer (0 at the bottom); anything else is an
# application (3).
LAYERS = {"network": 0, "config": 0, "data": 1, "checkpoints": 1, "inference": 2,
          "metrics": 2}


def module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def layer(module: str) -> int:
    below = module.split(".")[1:2]
    return LAYERS.get(below[0], 3) if below else 3


def imported(path: pathlib.Path) -> set[str]:
    """The package's modules a file imports anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                whole = f"{node.module}.{alias.name}"
                found.add(whole if whole in MODULES else node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {name for name in found if name in MODULES}


GRAPH = {module: imported(path) - {module} for module, path in MODULES.items()}


def test_the_package_is_read():
    assert {"a2gnn_jax.network.model", "a2gnn_jax.inference.solve",
            "a2gnn_jax.localize.command"} <= set(MODULES)
    assert "a2gnn_jax.network.layers" in GRAPH["a2gnn_jax.network.model"]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_run_downward(module):
    upward = sorted(name for name in GRAPH[module] if layer(name) > layer(module))
    assert not upward, f"{module} (layer {layer(module)}) imports higher layers: {upward}"


def test_no_circle_of_imports():
    """No module reaches itself through the modules it imports (a package's
    `__init__` importing its own modules is the package's, not a circle, unless one of
    them imports the package back)."""
    circles = []
    for start in MODULES:
        stack, seen = [(start, (start,))], set()
        while stack:
            module, path = stack.pop()
            for name in GRAPH[module]:
                if name == start:
                    circles.append(" -> ".join(path + (start,)))
                elif name not in seen:
                    seen.add(name)
                    stack.append((name, path + (name,)))
    assert not circles, "\n".join(sorted(set(circles))[:10])
