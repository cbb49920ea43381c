"""The tables the commands print: a plan's summary row, the Monte Carlo rows of ``validate`` (and
``compare --validate``), the row of ``run``."""

from __future__ import annotations

from typing import Any

import numpy as np


def _summary_row(label: str, res: Any) -> dict[str, Any]:
    p = res.path
    return {
        "planner": label,
        "nodes": res.n_nodes,
        "goal_reached": res.goal_reached,
        "path_cost": None if p is None else round(p.cost, 4),
        "min_clearance_m": None if p is None else round(p.min_clearance, 4),
        "max_step_risk": None if p is None else round(float(p.risk.max()), 5),
        "planning_s": round(res.planning_s, 3),
    }


def _print_table(rows: list[dict[str, Any]]) -> None:
    cols = list(rows[0])
    cells = [[("-" if r[c] is None else str(r[c])) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)))


def _validate_rows(label: str, report: Any) -> list[dict[str, Any]]:
    rows = []
    alpha = report.plan.alpha
    for name, fr in report.families.items():
        t = int(np.argmax(fr.step_total))
        rows.append({
            "planner": label,
            "noise": name,
            "worst_step_violation": f"{fr.step_total[t]:.4f} [{fr.step_total_ci[0][t]:.4f}, "
                                    f"{fr.step_total_ci[1][t]:.4f}]",
            "alpha": alpha,
            "exceeds_alpha": bool(fr.step_total_ci[0][t] > alpha),
            "worst_ratio": round(fr.worst_ratio, 3),
            "attack_mass": (None if fr.worst_case is None
                            else f"{fr.worst_case.kind} {fr.worst_case.mass:.4f} @{fr.worst_case.step}"
                            + (" searched" if getattr(fr.worst_case, "search", None) else "")),
            "path_collision": round(fr.path_collision, 4),
            "moment_err": f"{fr.mean_error.max():.3f}/{fr.cov_error.max():.3f}",
            "cov_ratio": ("-" if fr.cov_ratio is None or not np.isfinite(fr.cov_ratio[1:]).any()
                          else f"{np.nanmax(fr.cov_ratio[1:]):.3f}"),
        })
        worst = fr.between_worst()
        if worst is not None:  # ofdr validate --between: the worst instant between two samples
            p, lo, hi, step, tau = worst
            rows[-1]["between_steps"] = f"{p:.4f} [{lo:.4f}, {hi:.4f}] @{step}+{tau:.2f}"
            rows[-1]["between_exceeds"] = bool(lo > alpha)
    return rows


def _run_row(res: Any) -> dict[str, Any]:
    s = res.summary()
    if not s["episodes"]:
        return {"episodes": 0}

    def rate(key: str) -> str:
        lo, hi = s[f"{key}_ci"]
        return f"{s[f'{key}_rate']:.3f} [{lo:.3f}, {hi:.3f}]"

    med = s["planning_s_per_replan_median"]
    ttg = s["time_to_goal_mean"]
    return {
        "replan": res.settings.replan, "noise": res.settings.noise, "episodes": s["episodes"],
        "success": rate("success"), "collision": rate("collision"),
        "worst_step": rate("worst_step"), "alpha": s["alpha"],
        "path_m": round(s["path_length_mean"], 3),
        "time_to_goal_s": None if ttg is None else round(ttg, 2),
        "replans/ep": round(s["replans_per_episode"], 1),
        "kept_old": s["replans_kept_old"],
        "s/replan": None if med is None else round(med, 3),
    }
