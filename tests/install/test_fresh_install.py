"""The install a Docker image does, without Docker (no engine here): a wheel built from the
repository, installed into a fresh venv, run from a read-only working directory by a process
that cannot write there (the image's non-root user in a root-owned directory).

The venv sees this interpreter's site-packages as a plain path entry (for numpy, scipy, ...),
so the editable install of the checkout is *not* active in it: only the wheel's files are.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _unprivileged() -> list[str]:
    """A command prefix under which the working directory's permission bits hold.

    As root: root without the capabilities that bypass file permissions (the Dockerfile's user
    is not root; another uid cannot use this machine's interpreter, which lives under /root).
    """
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without util-linux's setpriv: cannot drop the permission-bypass capabilities")
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search,-fowner", "--inh-caps=-all", "--"]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("fresh")
    # build from a copy of the sources: an in-tree build/ would keep files the tree no longer has
    src = root / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "runs", "out", "__pycache__",
                                                             ".pytest_cache", ".hypothesis", "tests"))
    wheels = root / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                            "-w", str(wheels), str(src)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("flightctl-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # dependencies from this interpreter, as plain paths: its .pth files (the editable finder) do not run
    Path(purelib, "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    inst = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "--quiet", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stderr[-3000:]
    ro = root / "readonly"
    ro.mkdir()
    data = root / "data"
    data.mkdir()
    ro.chmod(0o555)
    yield venv, ro, data
    ro.chmod(0o755)


def _run(installed, *args, timeout=300, shell_pipe: str | None = None):
    venv, ro, data = installed
    env = dict(os.environ, HOME=str(data), MPLCONFIGDIR=str(data / "mpl"), PYTHONNOUSERSITE="1")
    env.pop("PYTHONPATH", None)
    cmd = [*_unprivileged(), str(venv / "bin" / "flightctl"), *map(str, args)]
    if shell_pipe:
        cmd = ["bash", "-o", "pipefail", "-c", " ".join(f"'{c}'" for c in cmd) + f" | {shell_pipe}"]
    return subprocess.run(cmd, cwd=ro, env=env, capture_output=True, text=True, timeout=timeout)


def test_the_wheel_runs_its_own_files_not_the_checkout(installed):
    venv, _, _ = installed
    r = subprocess.run([str(venv / "bin" / "python"), "-c",
                        "import flightctl, sitl, flightctl.builtin_gains as g; print(flightctl.__file__, sitl.__file__, g.__file__)"],
                       capture_output=True, text=True, cwd="/", timeout=60)
    assert r.returncode == 0, r.stderr
    assert all(str(REPO) not in p and str(venv) in p for p in r.stdout.split()), r.stdout


def test_gains_by_name_from_a_read_only_directory(installed):
    r = _run(installed, "design", "hexa960", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["K1"] == pytest.approx(0.0813, abs=1e-4)
    r = _run(installed, "design", "gains/sitl_hexa960.toml", "--json")  # the README's form, from anywhere
    assert r.returncode == 0 and json.loads(r.stdout)["gains"] == "sitl_hexa960", r.stderr
    r = _run(installed, "design", "nonesuch")
    assert r.returncode == 2 and "hexa960" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_no_writable_cwd_is_a_one_line_error_and_out_works(installed):
    _, ro, data = installed
    r = _run(installed, "reproduce")
    assert r.returncode == 2 and "cannot create a run folder" in r.stderr and "--out" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not any(ro.iterdir())


def test_mission_on_the_sitl_json_through_json_tool(installed):
    """`flightctl mission run steps --sitl --json | python -m json.tool` from the installed wheel:
    the SITL's vehicle file and the built-in mission come from the package, stdout is pure JSON."""
    _, _, data = installed
    out = data / "steps"
    r = _run(installed, "mission", "run", "steps", "--sitl", "--json", "--out", out, timeout=600,
             shell_pipe=f"{sys.executable} -m json.tool")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert doc["exit_reason"] == "mission complete" and doc["out"] == str(out)
    assert (out / "flight.csv").stat().st_size > 10_000 and (out / "report.md").exists()
