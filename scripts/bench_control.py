#!/usr/bin/env python3
"""One controller tick (Kalman update + reference model + RM-ISMC + predict, both axes).

Three implementations of the same numbers: the reference one (filterpy + numpy objects), a
plain numpy matrix version, and the scalar hot path the runtime flies with. Reports p50/p99
in microseconds and the largest difference from the reference over a noisy flight.
"""

from __future__ import annotations

import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightctl.control import SteadyStateKalman, make_controller  # noqa: E402
from flightctl.control.fast import RmIsmcAxisTick  # noqa: E402
from flightctl.control.ismc import RmIsmc  # noqa: E402
from flightctl.design import design  # noqa: E402
from flightctl.gains import load_gains  # noqa: E402

GAINS = Path(__file__).resolve().parents[1] / "gains" / "hexa960.toml"
GAINS_ALL_OPTIONS = GAINS.with_name("px4_sih_hex.toml")
N = 20000


def _inputs(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    t = np.arange(n) * 0.02
    target = np.where((t % 20) < 10, 5.0, -3.0)
    return np.column_stack([0.05 * rng.standard_normal(n), 5 * np.sin(t / 3) + 0.3 * rng.standard_normal(n),
                            target]).tolist()


def _percentiles(samples_ns: list[int]) -> dict:
    a = np.asarray(samples_ns) / 1000.0
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()), "n": int(a.size)}


def _time(tick, inputs) -> dict:
    clock = time.perf_counter_ns
    out = []
    gc.disable()  # measure the tick, not a collection that happens to land in it
    try:
        for th, v, r in inputs:
            t0 = clock()
            tick(th, v, r)
            out.append(clock() - t0)
    finally:
        gc.enable()
    return _percentiles(out)


def run() -> dict:
    d = design(load_gains(GAINS))
    inputs = _inputs(N)

    ref_axes = [(SteadyStateKalman.from_design(d), RmIsmc.from_design(d)) for _ in range(2)]
    for kf, _ in ref_axes:
        kf.reset()

    def reference_tick(th, v, r):
        for kf, ctl in ref_axes:
            x = kf.update(np.array([th, v]))
            u = ctl.step(x, r).u_rad
            kf.predict(u)

    phi, gam, h, m = d.discrete.phi, d.discrete.gamma[:, 0], d.discrete.h, d.kalman_m
    ref = d.reference
    phm, gmm, s, s_as = ref.phi_m, ref.gamma_m[:, 0], d.surface.s, d.surface.s_as
    numpy_state = [[np.zeros(4), np.zeros(3), 0.0] for _ in range(2)]

    def numpy_tick(th, v, r):
        z = np.array([th, v])
        for st in numpy_state:
            x, xm, e_i = st
            x = x + m @ (z - h @ x)
            e = x[:3] - xm
            es = np.append(e, e_i)
            sigma = s @ es
            u = -(s_as @ es) / d.surface.sb + ref.k2 @ x[:3] + ref.k1 * r - d.surface.c / d.surface.sb * sigma / (abs(sigma) + d.surface.delta)
            u = min(max(u, -0.5), 0.5)
            st[0] = phi @ x + gam * u
            st[1] = phm @ xm + gmm * r
            st[2] = e_i + 0.02 * e[2]

    fast_axes = [RmIsmcAxisTick(d), RmIsmcAxisTick(d)]
    fx, fy = fast_axes

    def fast_tick(th, v, r):
        fx.tick(th, v, r)
        fy.tick(th, v, r)

    # the vehicle file with every option beyond the paper (dead time, tuned reference, feed-forward, hedging)
    d_all = design(load_gains(GAINS_ALL_OPTIONS))
    all_axes = [RmIsmcAxisTick(d_all), RmIsmcAxisTick(d_all)]

    def all_options_tick(th, v, r):
        all_axes[0].tick(th, v, r)
        all_axes[1].tick(th, v, r)

    return {
        "what": "one controller tick, both horizontal axes (Kalman update + RM-ISMC + reference model + predict)",
        "reference_filterpy_numpy": _time(reference_tick, inputs[:5000]),
        "plain_numpy": _time(numpy_tick, inputs),
        "scalar_hot_path": _time(fast_tick, inputs),
        "max_abs_diff_u_rad_vs_reference": _worst_difference(d, inputs),
        "scalar_hot_path_all_options": _time(all_options_tick, inputs),
        "max_abs_diff_u_rad_vs_reference_all_options": _worst_difference(d_all, inputs),
        "gains_all_options": GAINS_ALL_OPTIONS.stem,
        "target": "scalar_hot_path p99 < 15 us, diff < 1e-12",
    }


def _worst_difference(d, inputs) -> float:
    """Largest |u| difference over the whole noisy flight, the reference objects vs the hot path
    (the reference fed as the runtime feeds it: the estimate the law needs, the command sent)."""
    kf, ctl = SteadyStateKalman.from_design(d), make_controller("rmismc", d)
    kf.reset()
    ft = RmIsmcAxisTick(d)
    worst = 0.0
    for th, v, r in inputs:
        kf.update(np.array([th, v]))
        u_ref = ctl.step(kf.control_estimate(), r, v).u_rad
        kf.predict(u_ref)
        worst = max(worst, abs(ft.tick(th, v, r) - u_ref))
    return worst


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
