"""Shared fixtures: the real PX4 logs in ../shared/ulogs and a synthetic eq. (5) flight."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer

from flightctl.ident.fit import simulate_eq5

REPO_ROOT = Path(__file__).resolve().parents[2]
ULOG_DIR = REPO_ROOT.parent / "shared" / "ulogs"
X500 = "x500v2_fmuv6xrt_posctl_mission_pxulogrs.ulg"
QUADX = "quad_x_fmuv6c_stabilized_pxulogrs.ulg"
IRIS = "sitl_iris_takeoff_rtl_pyulog_events.ulg"
BENCH = "auav_x21_bench_pyulog_sample.ulg"
GAINS = REPO_ROOT / "gains" / "hexa960.toml"


def ulog_path(name: str) -> Path:
    path = ULOG_DIR / name
    if not path.exists():
        pytest.skip(f"real log {name} not found in {ULOG_DIR}")
    return path


@pytest.fixture
def ident_app() -> typer.Typer:
    """A CLI with only ``identify`` registered (isolated from the other command groups)."""
    from flightctl.ident.command import register

    app = typer.Typer(pretty_exceptions_enable=False)

    @app.callback()
    def _main() -> None:  # a callback keeps `identify` a named subcommand
        pass

    register(app)
    return app


def excitation_rad(n: int, dt_s: float, rng: np.random.Generator, amp_rad: float = 0.08) -> np.ndarray:
    """Attitude target: doublets of random sign and length plus a slow sine (rad)."""
    u = np.zeros(n)
    i = 0
    while i < n:
        width = int(rng.integers(int(0.4 / dt_s), int(2.0 / dt_s)))
        sign = rng.choice([-1.0, 1.0])
        u[i : i + width] = sign * amp_rad * rng.uniform(0.5, 1.0)
        u[i + width : i + 2 * width] = -u[i : i + width][: max(0, min(width, n - i - width))]
        i += 2 * width + int(rng.integers(0, int(1.5 / dt_s)))
    t = np.arange(n) * dt_s
    return u + 0.3 * amp_rad * np.sin(2 * np.pi * 0.05 * t)


def simulate_axis(u_rad: np.ndarray, dt_s: float, k: float, t: float, drag: float, t_d: float, g: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """(theta, v_d) of eq. (5) driven by ``u_rad``."""
    x = simulate_eq5(u_rad, dt_s, k, t, drag, t_d, g)
    return x[:, 0], x[:, 3]
