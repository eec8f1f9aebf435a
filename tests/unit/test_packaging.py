"""pyproject.toml lists its packages by hand (gains/ installs as flightctl.builtin_gains): the list
must name every package in the tree, or an installed flightctl would miss a module."""

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_every_package_in_the_tree_is_listed():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    mapped = config["package-dir"]
    tree = set()
    for top in ("flightctl", "sitl"):
        for init in (REPO / top).rglob("__init__.py"):
            if "__pycache__" not in init.parts:
                tree.add(".".join(init.parent.relative_to(REPO).parts))
    for name, folder in mapped.items():
        assert (REPO / folder / "__init__.py").exists(), folder
        tree.add(name)
    # a module folder without __init__.py would be skipped silently by the explicit list
    for top in ("flightctl", "sitl"):
        for py in (REPO / top).rglob("*.py"):
            assert (py.parent / "__init__.py").exists(), f"{py.parent} has modules but no __init__.py"
    assert listed == tree, (listed ^ tree)


def test_data_files_are_declared():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert config["flightctl.builtin_gains"] == ["*.toml"] and list((REPO / "gains").glob("*.toml"))
    assert config["flightctl.builtin_missions"] == ["*.toml"]
    assert config["sitl"] == ["vehicles/*.toml"]
