"""Multi-flight campaigns: the payload comparison (Table 4) and Monte Carlo sweeps.

Each flight is :func:`flightctl.runs.fly_run` on a fresh SITL (its own free ports). Flights run
in this process, in a local process pool, or on a dask.distributed cluster (``--dask
tcp://HOST:8786``: every worker starts its own SITLs). Sweeps vary the payload, the wind, the CG
offset or the model the controller was designed on, over seeds.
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


def run_specs(specs: list[RunSpec], jobs: int = 1, on_done: Callable[[dict], None] | None = None,
              dask_address: str | None = None) -> list[dict]:
    """Fly every spec, ``jobs`` at a time (separate processes when > 1), or on the dask.distributed
    scheduler at ``dask_address`` (as many at a time as it has worker threads); results in spec order."""
    results: list[dict | None] = [None] * len(specs)
    if dask_address is not None:
        return _run_on_dask(specs, dask_address, on_done)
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


def _run_on_dask(specs: list[RunSpec], address: str, on_done) -> list[dict]:
    from dask.distributed import Client, as_completed as dask_completed

    results: list[dict | None] = [None] * len(specs)
    with Client(address, timeout="20s") as client:
        # pure=False: two flights of the same spec are two flights, never one cached result
        futures = client.map(fly_run, specs, pure=False, key=[f"flight-{i}-{s.label}" for i, s in enumerate(specs)])
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_completed(futures):
            results[index[fut.key]] = fut.result()
            if on_done:
                on_done(results[index[fut.key]])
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


# what a sweep varies: (the value's unit, the nominal value every other is compared with)
SWEEPS = {"payload": ("kg", 0.0), "wind": ("m/s", 0.0), "cg": ("m", 0.0), "model": ("x k_att", 1.0)}


def _varied(kind: str, value: float, base: SitlSpec, gains: Path, out_dir: Path) -> tuple[SitlSpec, Path]:
    """The SITL and the gains file of one sweep point."""
    if kind == "payload":
        return dataclasses.replace(base, payload_kg=value), gains
    if kind == "wind":
        return dataclasses.replace(base, wind_mps=value), gains
    if kind == "cg":  # a lateral CG offset (the paper's attitude bias): y in m, FRD
        return dataclasses.replace(base, cg_offset_m=(0.0, value, 0.0) if value else None), gains
    if kind == "model":  # the controller designed on a model whose attitude gain is off by this factor
        from flightctl.gains import dump_gains, load_gains

        g = load_gains(gains)
        path = out_dir / f"gains_k_att_x{value:g}.toml"
        if not path.exists():
            out_dir.mkdir(parents=True, exist_ok=True)
            dump_gains(g.with_model(k_att=g.model.k_att * value), path,
                       header=f"{g.name} with k_att x {value:g} (model-error sweep point)")
        return base, path
    raise ValueError(f"unknown sweep {kind!r} (choose from {', '.join(SWEEPS)})")


def sweep_specs(mission: Mission, gains: Path, out_dir: Path, values: list[float], seeds: int, base: SitlSpec,
                controllers=CONTROLLERS, kind: str = "payload") -> list[RunSpec]:
    """Every (seed, value, controller) flight of a sweep; ``sweep_value`` in each spec's label."""
    unit, _ = SWEEPS[kind]
    specs = []
    for seed in range(seeds):
        for value in values:
            sitl, gains_path = _varied(kind, value, dataclasses.replace(base, seed=seed), gains, out_dir)
            for ctl in controllers:
                specs.append(RunSpec(mission, gains_path, out_dir / f"{ctl}_{kind}{value:g}_seed{seed}", controller=ctl,
                                     sitl=sitl, label=f"{ctl} {kind} {value:g} {unit} seed {seed}"))
    return specs


def sweep_value(result: dict, kind: str) -> float:
    """The swept value of one flight, read back from what it flew."""
    sitl = result.get("sitl") or {}
    if kind == "payload":
        return sitl.get("payload_kg", 0.0)
    if kind == "wind":
        return sitl.get("wind_mps", 0.0)
    if kind == "cg":
        return (sitl.get("cg_offset_m") or (0.0, 0.0, 0.0))[1]
    return float(Path(result["gains"]).stem.rsplit("x", 1)[1]) if "k_att_x" in result["gains"] else 1.0


def sweep_summary(results: list[dict], kind: str = "payload") -> dict:
    """Per controller and value: mean abs tracking error over seeds, and % change vs the nominal value."""
    unit, nominal = SWEEPS[kind]
    out: dict = {}
    for ctl in sorted({r["controller"] for r in results}):
        rows = [r for r in results if r["controller"] == ctl and "abs_error_mean_mps" in r["metrics"]]
        by_value: dict[float, list[float]] = {}
        for r in rows:
            by_value.setdefault(sweep_value(r, kind), []).append(r["metrics"]["abs_error_mean_mps"])
        values = sorted(by_value)
        means = [float(np.mean(by_value[v])) for v in values]
        base = means[values.index(nominal)] if nominal in values else None
        out[ctl] = {"sweep": kind, "unit": unit, "values": values, "abs_error_mean_mps": means,
                    "std": [float(np.std(by_value[v])) for v in values],
                    "exit_codes": sorted({r["exit_code"] for r in results if r["controller"] == ctl}),
                    "pct_change": [100.0 * (m - base) / base if base else None for m in means]}
        if kind == "payload":
            out[ctl]["payload_kg"] = values  # the name the payload sweep always had
    return out


def plot_sweep(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    kind, unit = "payload", "kg"
    for ctl, s in summary.items():
        kind, unit = s.get("sweep", "payload"), s.get("unit", "kg")
        pct = [p if p is not None else np.nan for p in s["pct_change"]]
        ax.plot(s["values"], pct, "o-", label=f"{'A (PID)' if ctl == 'pid' else 'C (RM-ISMC)' if ctl == 'rmismc' else ctl}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel(f"{kind} ({unit})")
    ax.set_ylabel(f"change in mean |r - v| vs nominal {kind} (%)")
    ax.set_title(f"Tracking-error change vs {kind} (SITL Monte Carlo)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
