"""The tables and the figure of a campaign, computed from its records.

One row per scenario × planner × α (a planner is a ``modes`` item with its variant of the
``[sweep.planner]`` axes), in grid order:

* ``runs``, ``errors`` (runs that raised; they count in neither numerator nor denominator below),
  ``successes``, ``success_rate`` = successes / (runs − errors) with its 95 % **Wilson** score
  interval ``success_ci_low``/``success_ci_high`` (the interval ``ofdr validate`` uses);
* ``cost_median``, ``cost_q1``, ``cost_q3`` over the runs that reached the goal (numpy's default
  linear percentiles), ``planning_s_median`` and ``nodes_median`` over the runs that did not raise;
* per noise family ``F``: ``F.validated`` (plans checked), ``F.worst_violation_median`` / ``_max``
  (over plans, of each plan's worst per-step P(inside any obstacle)), ``F.worst_ratio_median`` /
  ``_max``, ``F.worst_ratio_max_bonf_wilson95_low`` / ``_high`` (the 95 % interval of the plan with
  the largest ratio: Wilson score intervals of every step's collision count at the Bonferroni level
  ``1 − 0.05/steps``, divided by the step's allowance, maxima over steps — see
  :meth:`ofdr.montecarlo.report.FamilyReport.worst_ratio_interval`), ``F.exceeds_alpha`` (plans
  whose worst step's interval lies above α).

``summary.png``: one column of panels per scenario; the first row the success rate against α (one
line per planner, Wilson intervals as error bars), then one row per noise family with the median
worst-step violation against α (bars from the smallest to the largest plan) and α itself as the
dashed line to stay under. Each planner has its own colour and marker, and its points are shifted
a few percent of α sideways (the ticks are at the true α), so planners with equal numbers stay
distinguishable; a panel with nothing to draw says "no data" and why. Matplotlib's object API
(``Figure`` + Agg), never pyplot.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ofdr.errors import OutputError
from ofdr.montecarlo.validate import wilson_interval
from ofdr.results.atomic import atomic_write_bytes

GROUP = ("scenario", "planner", "alpha")


def _median(xs: Sequence[float]) -> float | None:
    return float(np.median(xs)) if xs else None


def _quantile(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def _finite(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def summarize(records: Sequence[Mapping[str, Any]], families: Sequence[str]) -> list[dict[str, Any]]:
    """Summary rows (plain dicts; None where a figure has no data), in the records' order.

    Parameters
    ----------
    records : sequence of mapping
        Records as :func:`ofdr.sweep.records.read_records` returns them.
    families : sequence of str
        The campaign's noise family labels.
    """
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in sorted(records, key=lambda r: r["index"]):
        groups.setdefault(tuple(r[k] for k in GROUP), []).append(r)
    rows = []
    for key, rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        good = [r for r in ok if r["goal_reached"]]
        n, k = len(ok), len(good)
        lo: float | None = None
        hi: float | None = None
        if n:
            lo, hi = (float(x[0]) for x in wilson_interval(np.array([k]), n))
        costs = [r["cost"] for r in good]
        row: dict[str, Any] = dict(zip(GROUP, key, strict=True))
        row.update({
            "runs": len(rs), "errors": len(rs) - n, "successes": k,
            "success_rate": k / n if n else None, "success_ci_low": lo, "success_ci_high": hi,
            "cost_median": _median(costs), "cost_q1": _quantile(costs, 25), "cost_q3": _quantile(costs, 75),
            "planning_s_median": _median([r["planning_s"] for r in ok]),
            "nodes_median": _median([r["nodes"] for r in ok]),
        })
        for fam in families:
            viol = [r[f"{fam}.worst_violation"] for r in ok if _finite(r.get(f"{fam}.worst_violation"))]
            rated = [r for r in ok if _finite(r.get(f"{fam}.worst_ratio"))]
            ratio = [r[f"{fam}.worst_ratio"] for r in rated]
            top = max(rated, key=lambda r: r[f"{fam}.worst_ratio"]) if rated else None
            row.update({
                f"{fam}.validated": len(viol),
                f"{fam}.worst_violation_median": _median(viol),
                f"{fam}.worst_violation_max": max(viol) if viol else None,
                f"{fam}.worst_ratio_median": _median(ratio),
                f"{fam}.worst_ratio_max": max(ratio) if ratio else None,
                # The interval of the plan that has the largest ratio (records of an older ofdr
                # have none: None).
                f"{fam}.worst_ratio_max_bonf_wilson95_low":
                    None if top is None else top.get(f"{fam}.worst_ratio_bonf_wilson95_low"),
                f"{fam}.worst_ratio_max_bonf_wilson95_high":
                    None if top is None else top.get(f"{fam}.worst_ratio_bonf_wilson95_high"),
                f"{fam}.exceeds_alpha": sum(bool(r.get(f"{fam}.exceeds_alpha")) for r in ok),
            })
        rows.append(row)
    return rows


def csv_bytes(rows: Sequence[Mapping[str, Any]], families: Sequence[str]) -> bytes:
    """``summary.csv``: the rows with full-precision numbers, an empty cell where there is no data."""
    cols = list(rows[0]) if rows else list(GROUP) + ["runs"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r[c] is None else repr(r[c]) if isinstance(r[c], float) else r[c] for c in cols])
    return buf.getvalue().encode()


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "-" if x is None else format(x, spec)


def table_rows(rows: Sequence[Mapping[str, Any]], families: Sequence[str]) -> list[dict[str, Any]]:
    """The printed table: one line per summary row, figures rounded for reading."""
    out = []
    for r in rows:
        d: dict[str, Any] = {
            "scenario": r["scenario"], "planner": r["planner"], "alpha": f"{r['alpha']:g}",
            "runs": r["runs"] if not r["errors"] else f"{r['runs']} ({r['errors']} failed)",
            "success [95% Wilson]": (f"{r['successes']}/{r['runs'] - r['errors']} "
                                     f"[{_fmt(r['success_ci_low'], '.2f')}, "
                                     f"{_fmt(r['success_ci_high'], '.2f')}]"),
            "cost median [IQR]": ("-" if r["cost_median"] is None else
                                  f"{r['cost_median']:.3f} [{r['cost_q1']:.3f}, {r['cost_q3']:.3f}]"),
            "plan s": _fmt(r["planning_s_median"], ".2f"),
        }
        for fam in families:
            lo, hi = (r.get(f"{fam}.worst_ratio_max_bonf_wilson95_{e}") for e in ("low", "high"))
            interval = "" if lo is None or hi is None else f" [{lo:.3g}, {hi:.3g}]"
            d[f"{fam} worst ratio med/max [95% Bonferroni-Wilson]"] = (
                "-" if r[f"{fam}.worst_ratio_median"] is None
                else f"{r[f'{fam}.worst_ratio_median']:.3g}/{r[f'{fam}.worst_ratio_max']:.3g}{interval}")
        out.append(d)
    return out


#: One marker per planner in ``summary.png`` (colour alone does not tell coinciding lines apart).
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")


def planner_offset(i: int, n: int, alphas: Sequence[float], log_x: bool) -> Any:
    """The sideways shift of planner ``i`` of ``n`` in ``summary.png``: its points sit a few percent
    of α beside the true α (ticks stay at the true values), so that planners with the same numbers
    stay visible side by side instead of hiding each other."""
    k = i - (n - 1) / 2
    if n <= 1:
        return lambda x: np.asarray(x, dtype=float)
    if log_x:
        factor = 1.0 + 0.04 * k
        return lambda x: np.asarray(x, dtype=float) * factor
    a = sorted(alphas)
    gap = min((b - c for b, c in zip(a[1:], a[:-1], strict=False)), default=a[0] if a else 1.0)
    step = 0.05 * (gap if gap > 0 else (a[0] or 1.0))
    return lambda x: np.asarray(x, dtype=float) + step * k


def figure(records: Sequence[Mapping[str, Any]], rows: Sequence[Mapping[str, Any]],
           families: Sequence[str]) -> Any:
    """``summary.png``'s :class:`matplotlib.figure.Figure` (see the module docstring)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullLocator

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    n_rows = 1 + len(families)
    fig = Figure(figsize=(4.2 * len(scenarios), 2.9 * n_rows), layout="constrained")
    axes = fig.subplots(n_rows, len(scenarios), squeeze=False)
    colors = {p: f"C{i % 10}" for i, p in enumerate(planners)}
    markers = {p: MARKERS[i % len(MARKERS)] for i, p in enumerate(planners)}
    alphas_all = sorted({r["alpha"] for r in rows})
    log_x = len(alphas_all) > 1 and alphas_all[-1] / alphas_all[0] >= 5
    shift = {p: planner_offset(i, len(planners), alphas_all, log_x) for i, p in enumerate(planners)}

    def no_data(ax: Any, why: str) -> None:
        t = ax.text(0.5, 0.5, f"no data\n({why})", transform=ax.transAxes, ha="center", va="center",
                    fontsize=8, color="0.4")
        t.set_gid("no-data")
    for j, scen in enumerate(scenarios):
        mine = [r for r in rows if r["scenario"] == scen]
        ax = axes[0, j]
        drawn = 0
        for p in planners:
            pr = sorted((r for r in mine if r["planner"] == p and r["success_rate"] is not None),
                        key=lambda r: r["alpha"])
            if not pr:
                continue
            drawn += 1
            x = shift[p](np.array([r["alpha"] for r in pr]))
            y = np.array([r["success_rate"] for r in pr])
            err = np.array([[r["success_rate"] - r["success_ci_low"] for r in pr],
                            [r["success_ci_high"] - r["success_rate"] for r in pr]])
            ax.errorbar(x, y, yerr=err, marker=markers[p], ms=4, capsize=2, color=colors[p], label=p,
                        gid=f"success:{p}", mfc="none" if len(planners) > 1 else colors[p])
        if not drawn:
            no_data(ax, "every run failed")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(scen, fontsize=9)
        if j == 0:
            ax.set_ylabel("success rate (95 % Wilson)", fontsize=8)
            if drawn:
                ax.legend(fontsize=6, loc="best")
        for i, fam in enumerate(families, start=1):
            bx = axes[i, j]
            drawn = 0
            for p in planners:
                xs, med, lo, hi = [], [], [], []
                for a in alphas_all:
                    v = [r[f"{fam}.worst_violation"] for r in records
                         if r["scenario"] == scen and r["planner"] == p and r["alpha"] == a
                         and r["status"] == "ok" and _finite(r.get(f"{fam}.worst_violation"))]
                    if v:
                        xs.append(a)
                        med.append(float(np.median(v)))
                        lo.append(min(v))
                        hi.append(max(v))
                if xs:
                    drawn += 1
                    m = np.array(med)
                    bx.errorbar(shift[p](np.array(xs)), m, yerr=[m - np.array(lo), np.array(hi) - m],
                                marker=markers[p], ms=4, capsize=2, color=colors[p], label=p,
                                gid=f"violation:{fam}:{p}", mfc="none" if len(planners) > 1 else colors[p])
            if not drawn:
                no_data(bx, f"no plan validated with {fam}")
            bx.plot(alphas_all, alphas_all, "k--", lw=1, label="α (stay under)", gid="alpha")
            bx.set_yscale("symlog", linthresh=1e-3)
            bx.set_ylim(bottom=-2e-4)  # room for the markers of plans with no violation
            if j == 0:
                bx.set_ylabel(f"{fam}: worst-step P(inside)", fontsize=8)
                bx.legend(fontsize=6, loc="best")
        for row_axes in axes[:, j]:
            if log_x:
                row_axes.set_xscale("log")
            # Ticks at the campaign's α values, written as they are in the spec.
            row_axes.set_xticks(alphas_all, [f"{a:g}" for a in alphas_all])
            row_axes.xaxis.set_minor_locator(NullLocator())
            row_axes.tick_params(labelsize=7)
        axes[-1, j].set_xlabel("α" + (" (planners' points side by side around each α)" if len(planners) > 1
                                      else ""), fontsize=8)
    return fig


def write_outputs(out: Path, records: Sequence[Mapping[str, Any]], families: Sequence[str],
                  run_id: str | None = None,
                  figure_too: bool = True) -> tuple[list[dict[str, Any]], list[Path]]:
    """Write ``summary.csv`` (and ``summary.png``) atomically; return the rows and the paths written."""
    rows = summarize(records, families)
    written = []
    target = out / "summary.csv"
    try:
        atomic_write_bytes(target, csv_bytes(rows, families))
        written.append(target)
        if figure_too and rows:
            # lazy: matplotlib, for the figures only
            from ofdr.plotting import render

            png = render(figure(records, rows, families), "png", run_id)
            target = out / "summary.png"
            atomic_write_bytes(target, png)
            written.append(target)
    except OSError as err:
        raise OutputError(f"{target}: could not write: {err.strerror or err}") from None
    return rows, written
