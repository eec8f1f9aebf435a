"""``flightctl reproduce``: the paper's simulation results (section 4.2-4.3) in one go.

Fig. 6 (reference model), Fig. 7 (RM-ISMC, 5 m/s step), Fig. 8-9 (Methods B and A),
Table 3 (mass -2/+2 kg on the linear model, 15 s window) and Fig. 13 (designs on the
deviated models s1/s2 flown on the nominal model). Each number sits beside the paper's.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightctl.design import PAPER_LQR_F, Design, design, design_summary
from flightctl.gains import Gains
from flightctl.metrics import step_metrics, tracking_error_stats
from flightctl.simulate import SimResult, Target, simulate

STEP = Target("step", 5.0)
WINDOW_S = 15.0
METHODS = (("A", "pid"), ("B", "lqr-ismc"), ("C", "rmismc"))

PAPER = {
    "K1": 0.0814,
    "K2": [-0.1424, -0.0880, -0.0586],
    "G": [0.003, 0.0293, 0.0],
    "F": list(PAPER_LQR_F),
    "fig7_peak_u_rad": 0.4,
    "fig7_settle_s": 6.0,
    # Table 3: (mean, variance) nominal, then changes for 'a' (-2 kg) and 'b' (+2 kg)
    "table3": {
        "A": {"ori": (0.5559, 1.2232), "a": (0.0494, -0.0480), "b": (-0.0257, 0.0268)},
        "B": {"ori": (0.5209, 1.2556), "a": (0.0596, -0.0626), "b": (-0.0231, 0.0313)},
        "C": {"ori": (0.4923, 1.2146), "a": (-0.0007, 0.0006), "b": (0.0004, -0.0003)},
    },
}

# Table 3 again through a filter with the force state (docs/design.md, "The filter's force state"):
# [kalman] disturbance_q, the random walk of the acceleration eq. (5) does not explain, in (m/s^2)^2
# per period. The paper's R = [0.1, 10] trusts the model so much that the state must be allowed to
# move (0.01 gives 11x, 0.1 21x); with disturbance_q = 0 it is the paper's filter (1.7x).
ROBUST_DISTURBANCE_Q = 0.1

DEVIATED_MODELS = {"s1": {"k_att": 0.8, "t_att_s": 0.3, "mass_kg": 5.0},
                   "s2": {"k_att": 1.0, "t_att_s": 0.2, "mass_kg": 4.0}}


@dataclass
class Reproduction:
    results: dict
    markdown: str


def _table3(d: Design, estimator: str) -> dict:
    """Mean/variance of r - v for A, B, C at m, m-2 kg, m+2 kg (the controllers keep their design)."""
    m0 = d.gains.model.mass_kg
    table = {}
    for label, kind in METHODS:
        row = {}
        for case, dm in (("ori", 0.0), ("a", -2.0), ("b", 2.0)):
            plant = d.gains.with_model(mass_kg=m0 + dm).model
            r = simulate(d, kind, STEP, WINDOW_S, plant="linear", plant_model=plant, estimator=estimator)
            row[case] = tracking_error_stats(r.target_mps, r.v_mps)
        ori = row["ori"]
        table[label] = {
            "ori": list(ori),
            "a": [row["a"][0] - ori[0], row["a"][1] - ori[1]],
            "b": [row["b"][0] - ori[0], row["b"][1] - ori[1]],
        }
    return table


def _mass_sensitivity(table: dict, label: str) -> float:
    """Largest |change in mean tracking error| over cases a and b."""
    return max(abs(table[label]["a"][0]), abs(table[label]["b"][0]))


def run(gains: Gains, out_dir: Path, plots: bool = True) -> Reproduction:
    out_dir.mkdir(parents=True, exist_ok=True)
    d = design(gains)
    summary = design_summary(d)
    runs: dict[str, SimResult] = {kind: simulate(d, kind, STEP, WINDOW_S) for _, kind in METHODS}
    step = {kind: step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad) for kind, r in runs.items()}

    # The paper designs under X_hat = X (section 3.2); Table 3 is reproduced that way, and
    # again through the steady-state Kalman filter to show what the estimator costs.
    table3 = _table3(d, "truth")
    table3_kalman = _table3(d, "kalman")
    ratio = _mass_sensitivity(table3, "A") / max(_mass_sensitivity(table3, "C"), 1e-12)
    ratio_kalman = _mass_sensitivity(table3_kalman, "A") / max(_mass_sensitivity(table3_kalman, "C"), 1e-12)
    # beyond the paper: the same through a filter that keeps a force state (both controllers use it)
    robust_q = gains.kalman.disturbance_q or ROBUST_DISTURBANCE_Q
    robust = dataclasses.replace(gains, kalman=dataclasses.replace(gains.kalman, disturbance_q=robust_q))
    table3_robust = _table3(design(robust), "kalman")
    ratio_robust = _mass_sensitivity(table3_robust, "A") / max(_mass_sensitivity(table3_robust, "C"), 1e-12)

    fig13 = {}
    fig13_runs = {"nominal": runs["rmismc"]}
    for name, changes in DEVIATED_MODELS.items():
        dd = design(gains.with_model(**changes))
        r = simulate(dd, "rmismc", STEP, WINDOW_S, plant_model=gains.model)
        fig13_runs[name] = r
        fig13[name] = step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad)

    ref_t, ref_v, ref_a = _reference_response(d)
    ref_settle = float(ref_t[np.nonzero(np.abs(ref_v - 5.0) > 0.1)[0][-1] + 1])
    results = {
        "design": summary,
        "fig6_reference_model": {"settle_2pct_s": ref_settle, "peak_a_mps2": float(np.max(ref_a))},
        "fig7_rmismc_step": step["rmismc"],
        "fig8_lqr_ismc_step": step["lqr-ismc"],
        "fig9_pid_step": step["pid"],
        "table3": table3,
        "table3_kalman": table3_kalman,
        "table3_mass_sensitivity_ratio_A_over_C": ratio,
        "table3_kalman_mass_sensitivity_ratio_A_over_C": ratio_kalman,
        "table3_kalman_force_state": table3_robust,
        "table3_kalman_force_state_disturbance_q": robust_q,
        "table3_kalman_force_state_mass_sensitivity_ratio_A_over_C": ratio_robust,
        "fig13": fig13,
        "paper": PAPER,
    }
    (out_dir / "reproduce.json").write_text(json.dumps(results, indent=2, default=float), encoding="utf-8")
    md = _markdown(results)
    (out_dir / "reproduce.md").write_text(md, encoding="utf-8")
    if plots:
        from flightctl import plots as P

        P.reference_model(ref_t, ref_v, ref_a, out_dir / "fig6_reference_model.png")
        P.step_response(runs["rmismc"], "Fig. 7: RM-ISMC, 5 m/s step", out_dir / "fig7_rmismc_step.png")
        P.step_response(runs["lqr-ismc"], "Fig. 8: Method B (LQR-ISMC)", out_dir / "fig8_lqr_ismc_step.png")
        P.step_response(runs["pid"], "Fig. 9: Method A (PID)", out_dir / "fig9_pid_step.png")
        P.mass_cases(d, out_dir / "fig10_12_mass_cases.png")
        P.compare_runs(fig13_runs, "Fig. 13: designed on s1/s2, flown on the nominal model",
                       out_dir / "fig13_model_robustness.png")
    return Reproduction(results, md)


def _reference_response(d: Design) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from flightctl.control import ReferenceModelState

    ref = ReferenceModelState(d.reference.phi_m, d.reference.gamma_m)
    n = int(round(WINDOW_S / d.dt_s)) + 1
    xs = np.zeros((n, 3))
    for k in range(n):
        xs[k] = ref.x
        ref.advance(5.0)
    return np.arange(n) * d.dt_s, xs[:, 2], xs[:, 1]


def _fmt(x: float) -> str:
    return f"{x:+.4f}" if abs(x) < 1 else f"{x:.4f}"


def _markdown(res: dict) -> str:
    p, dsg = res["paper"], res["design"]
    lines = [
        "# RM-ISMC paper reproduction",
        "",
        "Linear model of eq. (5), Table 1 parameters, 50 Hz, 5 m/s step at t = 0, 15 s window.",
        "",
        "## Design (Table 2)",
        "",
        "| quantity | paper | ours |",
        "|---|---|---|",
        f"| K1 | {p['K1']} | {dsg['K1']:.4f} |",
    ]
    for i, (a, b) in enumerate(zip(p["K2"], dsg["K2"])):
        lines.append(f"| K2[{i}] | {a} | {b:.4f} |")
    for i, (a, b) in enumerate(zip(p["G"], dsg["G"])):
        lines.append(f"| G[{i}] | {a} | {b:.4f} |")
    lq = dsg["lqr_ismc"]
    lines += [
        f"| F (Method B) | {p['F']} | {[round(x, 4) for x in lq['F']]} |",
        f"| F on [theta, v] (a = g theta) | {[round(x, 4) for x in lq['F_paper_on_theta_v']]} | "
        f"{[round(x, 4) for x in lq['F_reduced_theta_v']]} |",
        f"| eq. (12) residual | - | {dsg['reference_model']['eq12_residual']:.4f} |",
        "",
        "## Step responses (Fig. 6-9)",
        "",
        "| figure | quantity | paper | ours |",
        "|---|---|---|---|",
        f"| Fig. 6 | reference settles (0.1 m/s) | within 6 s | {res['fig6_reference_model']['settle_2pct_s']:.2f} s |",
        f"| Fig. 7 | RM-ISMC within 2 % | within 6 s | {res['fig7_rmismc_step']['settle_2pct_s']:.2f} s |",
        f"| Fig. 7 | RM-ISMC peak abs(u) | 0.4 rad | {res['fig7_rmismc_step']['peak_abs_u_rad']:.3f} rad |",
        f"| Fig. 7 | RM-ISMC steady error | - | {res['fig7_rmismc_step']['steady_error_mps']:.5f} m/s |",
        f"| Fig. 8 | Method B du sign changes (last 3 s) | small chatter | {res['fig8_lqr_ismc_step']['steady_du_sign_changes']} |",
        f"| Fig. 9 | PID within 2 % | - | {res['fig9_pid_step']['settle_2pct_s']:.2f} s |",
        "",
    ]
    ratio_keys = {"table3": "table3_mass_sensitivity_ratio_A_over_C",
                  "table3_kalman": "table3_kalman_mass_sensitivity_ratio_A_over_C",
                  "table3_kalman_force_state": "table3_kalman_force_state_mass_sensitivity_ratio_A_over_C"}
    for key, title in (("table3", "X_hat = X, as in the paper's design"),
                       ("table3_kalman", "through the steady-state Kalman filter"),
                       ("table3_kalman_force_state", "through the Kalman filter with the force state (beyond the "
                        f"paper: [kalman] disturbance_q = {res['table3_kalman_force_state_disturbance_q']:g})")):
        t = res[key]
        lines += [
            f"## Table 3: mass -2 kg ('a') / +2 kg ('b'), {title}",
            "",
            "| method | ori mean (paper / ours) | ori var | a: d mean | a: d var | b: d mean | b: d var |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, _ in METHODS:
            pp, oo = p["table3"][label], t[label]
            cells = [f"{pp['ori'][0]:.4f} / {oo['ori'][0]:.4f}", f"{pp['ori'][1]:.4f} / {oo['ori'][1]:.4f}"]
            for case in ("a", "b"):
                cells += [f"{_fmt(pp[case][0])} / {_fmt(oo[case][0])}", f"{_fmt(pp[case][1])} / {_fmt(oo[case][1])}"]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        ratio_key = ratio_keys[key]
        lines += ["", f"PID's largest change in mean error is {res[ratio_key]:.1f}x RM-ISMC's "
                      f"(paper: {0.0494 / 0.0007:.0f}x).", ""]
    lines += ["## Fig. 13: designs on deviated models, flown on the nominal model", "",
              "| design | within 2 % | peak abs(u) | steady error |", "|---|---|---|---|"]
    for name, m in res["fig13"].items():
        lines.append(f"| {name} | {m['settle_2pct_s']:.2f} s | {m['peak_abs_u_rad']:.3f} rad | {m['steady_error_mps']:.4f} m/s |")
    lines.append("")
    return "\n".join(lines)
