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


def test_one_version_source_and_an_spdx_license():
    """The version lives in flightctl/__init__.py only (pyproject reads it), so `flightctl --version`
    from a checkout and the wheel's metadata cannot disagree; the license is PEP 639's SPDX form."""
    import re
    import subprocess
    import sys

    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "flightctl.__version__"}
    version = re.search(r'^__version__ = "([^"]+)"$', (REPO / "flightctl" / "__init__.py").read_text(), re.M).group(1)
    r = subprocess.run([sys.executable, "-m", "flightctl", "--version"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout == f"flightctl {version}\n", (r.stdout, r.stderr)
    assert project["project"]["license"] == "BSD-3-Clause" and project["project"]["license-files"] == ["LICENSE"]
    assert (REPO / "LICENSE").read_text().startswith("BSD 3-Clause License")
    requires = project["build-system"]["requires"]
    assert any(re.fullmatch(r"setuptools>=(7[7-9]|[89]\d)(\.\d+)*", r) for r in requires), requires
