"""Start and stop a real PX4 SITL autopilot with SIH physics (no Gazebo), for tests and comparisons.

Where PX4 comes from (:func:`locate`), in order:

1. ``FLIGHTCTL_PX4_SITL`` (environment), either
   * a start script with our interface (``start [RUN_DIR]`` prints the run dir once PX4 says
     "Ready for takeoff", writes ``RUN_DIR/px4.pid`` and ``RUN_DIR/px4.log``; a ``stop`` script
     beside it is used to stop, else the pid is signalled), or
   * a PX4 build folder from ``make px4_sitl sihsim_hex`` (``PX4-Autopilot/build/px4_sitl_default``,
     holding ``bin/px4`` and ``etc/``), or the PX4-Autopilot source tree holding that build:
     we launch ``bin/px4`` ourselves exactly as the start script does (airframe by model name
     from ``etc/init.d-posix/airframes``, ``PX4_SIMULATOR=sihsim``, own working dir per run).
2. ``<repo>/../shared/px4-sih/start`` (the team's prebuilt PX4, upstream main, v1.17 line).

Ports of instance N (``PX4_INSTANCE``): PX4's offboard link sends to UDP 14540+N (connect
``udpin:0.0.0.0:14540+N``). Its GCS link listens on UDP 18570+N and sends to UDP 14550 *for
every instance* (px4-rc.mavlink gives it no remote port), so a ground station for instance N
should talk to 18570+N (``udpout:127.0.0.1:18570+N``, send a HEARTBEAT first): PX4 answers to
the sender. :class:`Px4Sitl` exposes both.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ENV_VAR = "FLIGHTCTL_PX4_SITL"
REPO = Path(__file__).resolve().parents[2]
DEFAULT_START = REPO.parent / "shared" / "px4-sih" / "start"


class Px4Error(RuntimeError):
    """PX4 could not be started or misbehaved (one line, with the log's tail where useful)."""


@dataclass(frozen=True)
class Px4Source:
    kind: str  # "script" or "build"
    path: Path  # the start script, or the build folder (holding bin/px4 and etc/)

    def describe(self) -> str:
        return f"{self.kind} {self.path}"


def _build_dir(path: Path) -> Path | None:
    for cand in (path, path / "build" / "px4_sitl_default"):
        if (cand / "bin" / "px4").is_file() and (cand / "etc" / "init.d-posix").is_dir():
            return cand
    return None


def locate() -> tuple[Px4Source | None, str]:
    """(where PX4 is, why not): the source to start, or None and a one-line reason."""
    override = os.environ.get(ENV_VAR)
    if override:
        p = Path(override).expanduser()
        if p.is_file() and os.access(p, os.X_OK):
            return Px4Source("script", p), ""
        build = _build_dir(p) if p.is_dir() else None
        if build is not None:
            return Px4Source("build", build), ""
        return None, (f"{ENV_VAR}={override} is neither an executable start script nor a PX4 build dir "
                      "(bin/px4 and etc/ from `make px4_sitl sihsim_hex`)")
    if DEFAULT_START.is_file() and os.access(DEFAULT_START, os.X_OK):
        return Px4Source("script", DEFAULT_START), ""
    return None, f"no PX4 SITL: {DEFAULT_START} not found and {ENV_VAR} not set"


def instance_free(instance: int) -> bool:
    """No PX4 (or client) holds instance N's UDP ports: PX4's 14580+N and 18570+N, the client's 14540+N."""
    import socket

    for port in (14580 + instance, 18570 + instance, 14540 + instance):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
        finally:
            sock.close()
    return True


def free_instance(candidates=(3, 4, 5, 6)) -> int | None:
    """The first PX4 instance of ``candidates`` whose ports are free (others may run PX4 at the same time)."""
    return next((n for n in candidates if instance_free(n)), None)


def ports(instance: int) -> dict[str, int]:
    return {"offboard": 14540 + instance, "gcs_local": 18570 + instance, "gcs_remote": 14550}


@dataclass
class Px4Sitl:
    """One PX4 SIH process. Use as a context manager: it is always stopped on exit.

    ``params``: PX4 parameters set at boot (``PX4_PARAM_<NAME>``), e.g. ``{"SIH_MASS": 1.815}``.
    """

    instance: int = 3
    speed_factor: float = 5.0
    model: str = "sihsim_hex"
    params: dict = field(default_factory=dict)
    run_dir: Path | None = None
    source: Px4Source | None = None
    ready_timeout_s: float = 60.0
    wait_ready: bool = True
    _pid: int | None = None
    _own_dir: bool = False
    _log = None

    # ------------------------------------------------------------------ properties
    @property
    def offboard_url(self) -> str:
        return f"udpin:0.0.0.0:{14540 + self.instance}"

    @property
    def gcs_url(self) -> str:
        return f"udpout:127.0.0.1:{18570 + self.instance}"

    @property
    def system_id(self) -> int:
        return self.instance + 1

    @property
    def log_path(self) -> Path:
        return self.run_dir / "px4.log"

    def ulogs(self) -> list[Path]:
        """ULog files PX4 wrote in this run, oldest first."""
        root = self.run_dir / "rootfs" / "log"
        return sorted(root.rglob("*.ulg"), key=lambda p: (p.stat().st_mtime, p.name)) if root.exists() else []

    def log_tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no px4.log)"

    def alive(self) -> bool:
        if self._pid is None:
            return False
        try:
            os.kill(self._pid, 0)
        except OSError:
            return False
        # a zombie (our own child after exit) still answers kill 0
        try:
            with open(f"/proc/{self._pid}/stat") as f:
                return f.read().split(")")[-1].split()[0] != "Z"
        except OSError:
            return False

    # ------------------------------------------------------------------ lifecycle
    def _env(self) -> dict:
        env = dict(os.environ)
        env.update(PX4_INSTANCE=str(self.instance), SIH_MODEL=self.model, PX4_SIM_MODEL=self.model,
                   SIH_TIMEOUT=str(int(self.ready_timeout_s)))
        if self.speed_factor and self.speed_factor != 1:
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speed_factor:g}"
        else:
            env.pop("PX4_SIM_SPEED_FACTOR", None)
        for k in [k for k in env if k.startswith("PX4_PARAM_")]:
            del env[k]  # only the parameters this run asks for
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = f"{value:g}" if isinstance(value, float) else str(value)
        return env

    def start(self) -> "Px4Sitl":
        if self.source is None:
            src, why = locate()
            if src is None:
                raise Px4Error(why)
            self.source = src
        if self.run_dir is None:
            self.run_dir = Path(tempfile.mkdtemp(prefix="px4sih."))
            self._own_dir = True
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.source.kind == "script":
            self._start_script()
        else:
            self._start_build()
        return self

    def _start_script(self) -> None:
        try:
            proc = subprocess.run([str(self.source.path), str(self.run_dir)], env=self._env(), capture_output=True,
                                  text=True, timeout=self.ready_timeout_s + 30)
        except subprocess.TimeoutExpired:
            self._read_pid()
            self.stop()
            raise Px4Error(f"{self.source.path} did not return in {self.ready_timeout_s + 30:g} s") from None
        self._read_pid()
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
            self.stop()
            raise Px4Error(f"PX4 did not start ({self.source.path}): {tail}")

    def _read_pid(self) -> None:
        try:
            self._pid = int((self.run_dir / "px4.pid").read_text().strip())
        except (OSError, ValueError):
            self._pid = None

    def _start_build(self) -> None:
        build = self.source.path
        airframes = build / "etc" / "init.d-posix" / "airframes"
        autostart = next((p.name.split("_", 1)[0] for p in airframes.iterdir()
                          if p.name.split("_", 1)[-1] == self.model and p.name.split("_", 1)[0].isdigit()), None)
        if autostart is None:
            raise Px4Error(f"no airframe for model {self.model} in {airframes}")
        rootfs = self.run_dir / "rootfs"
        rootfs.mkdir(parents=True, exist_ok=True)
        env = self._env()
        env.update(PX4_SYS_AUTOSTART=autostart, PX4_SIMULATOR="sihsim", PX4_SIM_MODEL=self.model)
        self._log = open(self.log_path, "wb")
        proc = subprocess.Popen([str(build / "bin" / "px4"), "-i", str(self.instance), "-d", "-w", str(rootfs),
                                 str(build / "etc")], cwd=self.run_dir, env=env, stdout=self._log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self._pid = proc.pid
        self._proc = proc
        (self.run_dir / "px4.pid").write_text(str(proc.pid))
        if not self.wait_ready:
            return
        t_end = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < t_end:
            if proc.poll() is not None:
                tail = self.log_tail()
                self.stop()
                raise Px4Error(f"PX4 exited during start-up (code {proc.returncode}):\n{tail}")
            if b"Ready for takeoff" in self.log_path.read_bytes():
                return
            time.sleep(0.1)
        tail = self.log_tail()
        self.stop()
        raise Px4Error(f"PX4 not ready after {self.ready_timeout_s:g} s:\n{tail}")

    def stop(self) -> None:
        """Stop this PX4 (by its pid only; the stop script beside a start script if there is one)."""
        if self.run_dir is None:
            return
        stop_script = self.source.path.with_name("stop") if self.source and self.source.kind == "script" else None
        if stop_script is not None and stop_script.is_file():
            subprocess.run([str(stop_script), str(self.run_dir)], timeout=30, capture_output=True)
        if self.alive():
            try:
                os.kill(self._pid, signal.SIGTERM)
            except OSError:
                pass
            t_end = time.monotonic() + 5.0
            while self.alive() and time.monotonic() < t_end:
                time.sleep(0.05)
            if self.alive():
                try:
                    os.kill(self._pid, signal.SIGKILL)
                except OSError:
                    pass
        proc = getattr(self, "_proc", None)
        if proc is not None:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        if self._log is not None:
            self._log.close()
            self._log = None
        self._pid = None

    def cleanup(self) -> None:
        """Remove a run dir we created ourselves (after :meth:`stop`)."""
        if self._own_dir and self.run_dir is not None:
            shutil.rmtree(self.run_dir, ignore_errors=True)

    def __enter__(self) -> "Px4Sitl":
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()
