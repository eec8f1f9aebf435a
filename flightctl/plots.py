"""Matplotlib figures for simulations and the paper reproduction (PNG, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: CI and companion computers have no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flightctl.simulate import SimResult, Target, simulate  # noqa: E402


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reference_model(t: np.ndarray, v: np.ndarray, a: np.ndarray, path: Path) -> None:
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax1.plot(t, np.full_like(t, 5.0), "r", label="target r")
    ax1.plot(t, v, "b", label="reference v_m")
    ax1.set_ylabel("velocity (m/s)")
    ax1.legend()
    ax2.plot(t, a, "b", label="reference a_m")
    ax2.set_ylabel("acceleration (m/s²)")
    ax2.set_xlabel("time (s)")
    ax1.set_title("Fig. 6: reference model, 5 m/s step")
    _save(fig, path)


def step_response(r: SimResult, title: str, path: Path) -> None:
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax1.plot(r.t_s, r.target_mps, "r", label="target")
    ax1.plot(r.t_s, r.v_ref_mps, "g--", label="tracked reference")
    ax1.plot(r.t_s, r.v_mps, "b", label="velocity")
    ax1.set_ylabel("m/s")
    ax1.legend()
    ax2.plot(r.t_s, r.a_mps2, "b", label="acceleration")
    ax2.set_ylabel("m/s²")
    ax2.legend()
    ax3.plot(r.t_s, r.u_rad, "k", label="attitude target u")
    ax3.set_ylabel("rad")
    ax3.set_xlabel("time (s)")
    ax3.legend()
    ax1.set_title(title)
    _save(fig, path)


def compare_runs(runs: dict[str, SimResult], title: str, path: Path) -> None:
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    first = next(iter(runs.values()))
    ax1.plot(first.t_s, first.target_mps, "r", label="target")
    for name, r in runs.items():
        ax1.plot(r.t_s, r.v_mps, label=name)
        ax2.plot(r.t_s, r.target_mps - r.v_mps, label=name)
        ax3.plot(r.t_s, r.u_rad, label=name)
    ax1.set_ylabel("velocity (m/s)")
    ax2.set_ylabel("error r - v (m/s)")
    ax3.set_ylabel("u (rad)")
    ax3.set_xlabel("time (s)")
    for ax in (ax1, ax2, ax3):
        ax.legend()
    ax1.set_title(title)
    _save(fig, path)


def mass_cases(d, path: Path) -> None:
    """Fig. 10-12: tracking error of A, B, C at m, m-2 kg, m+2 kg (state feedback, X_hat = X)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    m0 = d.gains.model.mass_kg
    for ax, (label, kind) in zip(axes, (("A", "pid"), ("B", "lqr-ismc"), ("C", "rmismc"))):
        for case, dm in (("ori", 0.0), ("a: -2 kg", -2.0), ("b: +2 kg", 2.0)):
            r = simulate(d, kind, Target("step", 5.0), 15.0, plant_model=d.gains.with_model(mass_kg=m0 + dm).model,
                         estimator="truth")
            ax.plot(r.t_s, r.target_mps - r.v_mps, label=case)
        ax.set_ylabel(f"{label}: r - v (m/s)")
        ax.set_ylim(-0.3, 0.6)
        ax.legend()
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title("Fig. 10-12: tracking error under mass change")
    _save(fig, path)
