"""Multi-flight campaigns: the payload comparison (Table 4) and its Monte Carlo sweep.

Each flight is :func:`flightctl.runs.fly_run` on a fresh SITL; the sweep runs flights in
parallel processes (each SITL on its own free ports).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

import numpy as np

from flightctl.mission import Mission
from flightctl.runs import RunSpec, SitlSpec, fly_run

PAPER_PAYLOAD_KG = 4.86  # +81.5 % on 5.96 kg
CONTROLLERS = ("pid", "rmismc")


def payload_specs(mission: Mission, gains: Path, out_dir: Path, base: SitlSpec, payload_kg: float = PAPER_PAYLOAD_KG,
                  controllers=CONTROLLERS) -> list[RunSpec]:
    """Without and with payload, for each controller (same seed, same wind)."""
    specs = []
    for ctl in controllers:
        for kg in (0.0, payload_kg):
            label = f"{ctl} {'+' + format(kg, 'g') + ' kg' if kg else 'no payload'}"
            specs.append(RunSpec(mission, gains, out_dir / f"{ctl}_{kg:g}kg", controller=ctl,
                                 sitl=dataclasses.replace(base, payload_kg=kg), label=label))
    return specs


def run_specs(specs: list[RunSpec], jobs: int = 1, on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Fly every spec, ``jobs`` at a time (separate processes when > 1); results in spec order."""
    results: list[dict | None] = [None] * len(specs)
    if jobs <= 1:
        for i, spec in enumerate(specs):
            results[i] = fly_run(spec)
            if on_done:
                on_done(results[i])
        return results  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(fly_run, spec): i for i, spec in enumerate(specs)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if on_done:
                on_done(results[futures[fut]])
    return results  # type: ignore[return-value]


def parse_range(text: str) -> list[float]:
    """``0:6:0.5`` -> [0, 0.5, ..., 6]; ``4.86`` -> [4.86]; ``0,2,4.86`` -> the list."""
    try:
        if ":" in text:
            lo, hi, step = (float(x) for x in text.split(":"))
            if step <= 0 or hi < lo:
                raise ValueError
            n = int(round((hi - lo) / step))
            return [round(lo + i * step, 6) for i in range(n + 1)]
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"bad range {text!r}: use LO:HI:STEP or a comma list") from None


def sweep_specs(mission: Mission, gains: Path, out_dir: Path, payloads: list[float], seeds: int, base: SitlSpec,
                controllers=CONTROLLERS) -> list[RunSpec]:
    specs = []
    for seed in range(seeds):
        for kg in payloads:
            for ctl in controllers:
                sitl = dataclasses.replace(base, payload_kg=kg, seed=seed)
                specs.append(RunSpec(mission, gains, out_dir / f"{ctl}_{kg:g}kg_seed{seed}", controller=ctl,
                                     sitl=sitl, label=f"{ctl} {kg:g} kg seed {seed}"))
    return specs


def sweep_summary(results: list[dict]) -> dict:
    """Per controller and payload: mean abs tracking error over seeds, and % change vs 0 kg."""
    out: dict = {}
    for ctl in sorted({r["controller"] for r in results}):
        rows = [r for r in results if r["controller"] == ctl and "abs_error_mean_mps" in r["metrics"]]
        by_kg: dict[float, list[float]] = {}
        for r in rows:
            by_kg.setdefault(r["sitl"]["payload_kg"], []).append(r["metrics"]["abs_error_mean_mps"])
        kgs = sorted(by_kg)
        means = [float(np.mean(by_kg[k])) for k in kgs]
        base = means[0] if kgs and kgs[0] == 0.0 else None
        out[ctl] = {"payload_kg": kgs, "abs_error_mean_mps": means,
                    "std": [float(np.std(by_kg[k])) for k in kgs],
                    "pct_change": [100.0 * (m - base) / base if base else None for m in means]}
    return out


def plot_sweep(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for ctl, s in summary.items():
        pct = [p if p is not None else np.nan for p in s["pct_change"]]
        ax.plot(s["payload_kg"], pct, "o-", label=f"{'A (PID)' if ctl == 'pid' else 'C (RM-ISMC)' if ctl == 'rmismc' else ctl}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("payload (kg)")
    ax.set_ylabel("change in mean |r - v| vs no payload (%)")
    ax.set_title("Tracking-error change vs payload (SITL Monte Carlo)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
