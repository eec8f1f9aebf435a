"""The SITL's import layers, as its sub-packages say: physics <- autopilot <- mavlink <- faults <- the
server and its tools (sitl/README.md, "Layout"). A module imports only its own layer and the ones below;
nothing in a layer imports the top (server, options, runner, client, cli)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SITL = Path(__file__).resolve().parents[2] / "sitl"
LAYERS = ("physics", "autopilot", "mavlink", "faults")


def _sitl_imports(path: Path) -> set[str]:
    """The sitl modules ``path`` imports (dotted, relative imports resolved; ``from m import n`` as
    both ``m`` and ``m.n``)."""
    package = ".".join(path.relative_to(SITL.parent).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]  # a name may be a module or not: same layer
            out.update(n for n in names if n.startswith("sitl."))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("sitl"))
    return out


def _layer(module: str) -> int:
    """0-3 for the sub-packages, 4 for the top of sitl."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else len(LAYERS)


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_itself_and_the_layers_below(layer):
    modules = sorted((SITL / layer).glob("*.py"))
    assert len(modules) >= 4, modules  # __init__ and its modules: the layer is there
    for path in modules:
        for imported in _sitl_imports(path):
            assert _layer(imported) <= LAYERS.index(layer), f"{path.relative_to(SITL.parent)} imports {imported}"


def test_the_resolver_sees_what_a_layer_imports():
    """The check above can fail: the server's own imports reach every layer."""
    seen = {_layer(m) for m in _sitl_imports(SITL / "server.py")}
    assert seen >= {0, 1, 2, 3}, seen
    assert "sitl.physics.quat" in _sitl_imports(SITL / "autopilot" / "vehicle.py")
