"""The identification figure, like the paper's Fig. 4: measured vs model attitude, and measured
vs model delayed velocity, per axis (file output only; matplotlib with the Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightctl.ident.fit import attitude_model_windows, velocity_model_windows
from flightctl.ident.identify import AxisResult

_AXIS_TITLE = {"x": "x (forward): theta = -pitch", "y": "y (right): theta = roll"}


def _on_grid(n: int, windows, pieces) -> np.ndarray:
    out = np.full(n, np.nan)
    for w, p in zip(windows, pieces):
        out[w.i0 : w.i1] = p
    return out


def plot_identification(results: list[AxisResult], path: str | Path, dt_s: float, gravity_mps2: float, title: str = "") -> None:
    """Write the figure to ``path`` (format from the suffix, e.g. .png, .pdf)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(results), figsize=(7.0 * len(results), 6.5), squeeze=False, sharex="col")
    for col, r in enumerate(results):
        s = r.signals
        n = s.t_s.size
        sp_w = [s.theta_sp_rad[w.i0 : w.i1] for w in r.attitude_windows]
        th_w = [s.theta_rad[w.i0 : w.i1] for w in r.attitude_windows]
        model = _on_grid(n, r.attitude_windows, attitude_model_windows(r.attitude, sp_w, th_w, dt_s))
        ax = axes[0, col]
        ax.plot(s.t_s, np.degrees(s.theta_sp_rad), lw=0.8, color="0.6", label="attitude target")
        ax.plot(s.t_s, np.degrees(s.theta_rad), lw=1.0, color="C0", label="measured")
        ax.plot(s.t_s, np.degrees(model), lw=1.0, color="C3", ls="--",
                label=f"model K={r.attitude.k_att:.2f}, T={r.attitude.t_att_s:.3f} s (R2 {r.attitude.quality.r2:.2f})")
        for w in r.attitude_windows:
            ax.axvspan(s.t_s[w.i0], s.t_s[w.i1 - 1], color="C2", alpha=0.06, lw=0)
        ax.set_ylabel("theta (deg)")
        ax.set_title(_AXIS_TITLE[r.axis])
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)

        ax = axes[1, col]
        ax.plot(s.t_s, s.v_mps, lw=1.0, color="C0", label="measured velocity")
        if r.velocity is not None:
            dr_w = [s.theta_drive_rad[w.i0 : w.i1] for w in r.velocity_windows]
            v_w = [s.v_mps[w.i0 : w.i1] for w in r.velocity_windows]
            vm = _on_grid(n, r.velocity_windows, velocity_model_windows(r.velocity, dr_w, v_w, dt_s, gravity_mps2))
            ax.plot(s.t_s, vm, lw=1.0, color="C3", ls="--",
                    label=f"model v_d, 2Cv/m={r.velocity.drag_per_s:.3f} 1/s, t_d={r.velocity.t_d_s:.3f} s"
                          f" (R2 {r.velocity.quality.r2:.2f})")
            for w in r.velocity_windows:
                ax.axvspan(s.t_s[w.i0], s.t_s[w.i1 - 1], color="C2", alpha=0.06, lw=0)
        else:
            ax.text(0.5, 0.5, "velocity fit refused:\n" + (r.velocity_error or "not fitted"), transform=ax.transAxes,
                    ha="center", va="center", fontsize=8, wrap=True)
        ax.set_ylabel("v (m/s), heading frame")
        ax.set_xlabel("time since first sample (s)")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
