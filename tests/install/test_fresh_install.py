"""The install a Docker image does, without Docker: there is no Docker engine on the development
machines or CI (the ``docker`` CLI may be there, its daemon is not), so this is the stand-in.

The wheel is built from exactly what the Dockerfile copies into its build folder: its COPY lines
are parsed and those paths (less .dockerignore's patterns) copied into the test's build folder,
so a folder pyproject.toml needs and the Dockerfile forgets fails here as ``docker build`` would.
The wheel is installed into a fresh venv and run from a read-only working directory by a process
that cannot write there (the image's non-root user in a root-owned directory).

The venv sees this interpreter's site-packages as a plain path entry (for numpy, scipy, ...),
so the editable install of the checkout is *not* active in it: only the wheel's files are.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shlex
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "Dockerfile"


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, its arguments) in order: continuation lines joined, comments dropped."""
    out, current = [], ""
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue  # Docker drops comment lines, inside a continued instruction too
        if stripped.endswith("\\"):
            current += stripped[:-1] + " "
            continue
        word, _, rest = (current + stripped).partition(" ")
        out.append((word.upper(), rest.strip()))
        current = ""
    return out


def build_folder(instructions: list[tuple[str, str]]) -> str:
    """The folder the image's ``pip install DIR`` builds the package from."""
    for word, rest in instructions:
        m = re.search(r"pip install(?:\s+-\S+)*\s+(/\S+)", rest) if word == "RUN" else None
        if m:
            return m.group(1).rstrip("/")
    raise AssertionError("Dockerfile: no `RUN pip install DIR`")


def build_copies(instructions: list[tuple[str, str]], build: str) -> list[tuple[list[str], str]]:
    """(sources, destination) of every COPY into the build folder."""
    out = []
    for word, rest in instructions:
        if word not in ("COPY", "ADD"):
            continue
        args = json.loads(rest) if rest.startswith("[") else shlex.split(rest)
        flags = [a for a in args if a.startswith("--")]
        *sources, dest = [a for a in args if not a.startswith("--")]
        if not (dest == build or dest.startswith(build + "/")):
            continue
        # what this stand-in does not model must fail loudly, not build something else
        assert word == "COPY" and not any(f.startswith("--from") for f in flags), f"Dockerfile: {word} {rest}"
        out.append((sources, dest))
    return out


def dockerignore_matcher(context: Path):
    """Whether a path (relative to the build context) is left out by .dockerignore."""
    path = context / ".dockerignore"
    lines = path.read_text().splitlines() if path.exists() else []
    patterns = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    assert not any(p.startswith("!") for p in patterns), ".dockerignore: exceptions (!) are not modelled here"

    def ignored(rel: Path) -> bool:
        parts = rel.parts
        for p in patterns:
            if p.startswith("**/"):
                if any(fnmatch.fnmatchcase("/".join(parts[i:]), p[3:]) for i in range(len(parts))):
                    return True
            elif any(fnmatch.fnmatchcase("/".join(parts[:i]), p.rstrip("/")) for i in range(1, len(parts) + 1)):
                return True  # a folder's pattern leaves out everything under it
        return False

    return ignored


def copy_like_docker(context: Path, dockerfile_text: str, target: Path) -> list[str]:
    """Copy what the Dockerfile's COPY lines put into its build folder to ``target``, with
    Docker's rules (a folder's contents go into the destination; files into a destination ending
    in / keep their names); returns the sources named."""
    instructions = dockerfile_instructions(dockerfile_text)
    build = build_folder(instructions)
    ignored = dockerignore_matcher(context)
    named = []
    target.mkdir(parents=True, exist_ok=True)
    for sources, dest in build_copies(instructions, build):
        base = target / dest[len(build):].lstrip("/")
        into_folder = dest.endswith("/") or len(sources) > 1
        for pattern in sources:
            matches = sorted(context.glob(pattern))
            assert matches, f"Dockerfile: COPY {pattern}: not in the build context"
            for src in matches:
                rel = src.relative_to(context)
                assert not ignored(rel), f"Dockerfile: COPY {rel}: left out by .dockerignore"
                named.append(str(rel))
                if src.is_dir():
                    shutil.copytree(src, base, dirs_exist_ok=True, ignore=lambda d, names: [
                        n for n in names if ignored((Path(d) / n).relative_to(context))])
                else:
                    dst = base / src.name if into_folder else base
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, dst)
    return named


def build_wheel(src: Path, wheels: Path) -> subprocess.CompletedProcess:
    """``pip wheel`` of ``src`` with this interpreter's setuptools (no network), verbose: the
    backend's warnings are in the output."""
    return subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-v",
                           "-w", str(wheels), str(src)], capture_output=True, text=True, timeout=300)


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
def built(tmp_path_factory):
    """(the wheel, pip's build log) from exactly what the Dockerfile copies (a fresh copy: an
    in-tree build/ would keep files the tree no longer has)."""
    root = tmp_path_factory.mktemp("docker-build")
    src = root / "src"
    copy_like_docker(REPO, DOCKERFILE.read_text(), src)
    wheels = root / "wheels"
    build = build_wheel(src, wheels)
    assert build.returncode == 0, (build.stdout + build.stderr)[-3000:]
    (wheel,) = wheels.glob("flightctl-*.whl")
    return wheel, build.stdout + build.stderr


@pytest.fixture(scope="module")
def installed(tmp_path_factory, built):
    root = tmp_path_factory.mktemp("fresh")
    wheel, _ = built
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


def test_the_build_folder_is_what_the_dockerfile_copies(tmp_path):
    """The package's own inputs are all copied (pyproject maps gains/ and faults/ to packages, the
    readme and the license file are metadata), and nothing else of the tree: no tests, no runs."""
    named = copy_like_docker(REPO, DOCKERFILE.read_text(), tmp_path / "src")
    assert sorted(named) == sorted(["pyproject.toml", "README.md", "LICENSE", "flightctl", "sitl", "gains", "faults"])
    assert sorted(p.name for p in (tmp_path / "src").iterdir()) == sorted(named)
    assert not list((tmp_path / "src").rglob("__pycache__")), ".dockerignore's **/__pycache__ applies"


def test_a_folder_the_dockerfile_forgets_fails_the_build(tmp_path):
    """The stand-in can fail: without its COPY of faults/ (the Dockerfile's old bug) no wheel builds."""
    text = DOCKERFILE.read_text()
    forgetful = re.sub(r"(?m)^COPY faults .*\n", "", text)
    assert forgetful != text, "the Dockerfile copies faults/ on a line of its own"
    copy_like_docker(REPO, forgetful, tmp_path / "src")
    build = build_wheel(tmp_path / "src", tmp_path / "wheels")
    assert build.returncode != 0 and "package directory 'faults' does not exist" in build.stdout + build.stderr


def test_the_image_user_may_open_serial_ports():
    """No engine to run `id pilot` in: the Dockerfile's useradd is read instead (dialout owns the
    serial devices on Debian, the image's base)."""
    runs = " ".join(rest for word, rest in dockerfile_instructions(DOCKERFILE.read_text()) if word == "RUN")
    m = re.search(r"useradd ([^&;]*)", runs)
    assert m, "the Dockerfile creates its user"
    args = shlex.split(m.group(1))
    assert args[-1] == "pilot" and "dialout" in args[args.index("--groups") + 1].split(","), args
    assert ("USER", "pilot") in dockerfile_instructions(DOCKERFILE.read_text())


def test_the_wheel_has_its_license_and_one_version(built):
    """PEP 639 metadata (an SPDX expression, the LICENSE file in the wheel), no setuptools
    deprecation warning in the build, and the version flightctl/__init__.py holds."""
    wheel, log = built
    assert "SetuptoolsDeprecationWarning" not in log, log[-3000:]
    init = (REPO / "flightctl" / "__init__.py").read_text()
    version = re.search(r'^__version__ = "([^"]+)"', init, re.M).group(1)
    assert wheel.name.startswith(f"flightctl-{version}-")
    with zipfile.ZipFile(wheel) as z:
        meta = z.read(f"flightctl-{version}.dist-info/METADATA").decode()
        licence = z.read(f"flightctl-{version}.dist-info/licenses/LICENSE").decode()
    assert "License-Expression: BSD-3-Clause" in meta and "License-File: LICENSE" in meta, meta[:2000]
    assert f"Version: {version}\n" in meta
    assert "BSD 3-Clause License" in licence and "the flightctl developers" in licence


def test_version_faults_list_and_a_design_from_a_read_only_directory(installed):
    """What the Docker image's user runs first, from the image's files alone."""
    venv, ro, _ = installed
    r = _run(installed, "--version")
    version = re.search(r'^__version__ = "([^"]+)"', (REPO / "flightctl" / "__init__.py").read_text(), re.M).group(1)
    assert r.returncode == 0 and r.stdout == f"flightctl {version}\n", (r.stdout, r.stderr)
    r = _run(installed, "faults", "list", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert sorted(row["name"] for row in rows) == sorted(p.stem for p in (REPO / "faults").glob("*.toml"))
    assert all(row["file"].startswith(str(venv)) for row in rows), rows[0]["file"]
    r = _run(installed, "faults", "list")
    assert r.returncode == 0 and r.stdout == "" and "rtk-dropout-2s" in r.stderr, r.stderr
    r = _run(installed, "design", "px4_sih_hex", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["gains"] == "px4_sih_hex", r.stderr
    r = _run(installed, "design", "sitl_hexa960")
    assert r.returncode == 0 and r.stdout == "" and "K1" in r.stderr, r.stderr
    assert not any(ro.iterdir())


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
