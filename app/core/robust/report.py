"""The outputs of a sweep: table (Parquet + CSV), JSON summary and PNG plots.

Files in the output folder: ``cases.parquet``, ``cases.csv`` (one row per case: ``case``,
``gain_set``, the varied values, every metric as ``<test>.<metric>``, ``<test>.passed``,
``passed``, ``error``), ``summary.json``, ``passfail.png``, ``worst_heatmap.png`` and
``distributions.png``.  :func:`read_sweep` reads a folder back (the window's Runs panel).

"Worst" is by the metric's limit in the test file: the largest value under a ``max`` or
``abs_max`` limit (abs), the smallest under a ``min``; metrics without a limit have no
worst.  The "worst metric" of the plots is the limited metric with the lowest pass rate
(ties: the one closest to its limit).  The two most influential parameters are the varied
ones whose values explain most of that metric's spread (between-level variance share).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from app.core.testkinds import TestSpec

FILES = ("cases.parquet", "cases.csv", "summary.json", "passfail.png", "worst_heatmap.png", "distributions.png")


def limited_metrics(specs: list[TestSpec]) -> dict[str, tuple[str, float]]:
    """``<test>.<metric>`` -> (``max``|``min``|``abs_max``, limit) of every limit in the file."""
    out = {}
    for s in specs:
        for key, lim in s.limits.items():
            kind = "min" if "min" in lim and len(lim) == 1 else ("abs_max" if "abs_max" in lim else "max")
            out[f"{s.name}.{key}"] = (kind, lim[kind])
    return out


def _badness(kind: str, limit: float, v: float) -> float:
    """How bad a value is (larger is worse), for picking the worst case."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return math.inf
    if kind == "min":
        return -v
    return abs(v) if kind == "abs_max" else v


def summarise(rows: list[dict[str, Any]], specs: list[TestSpec], varied: list[str], *,
              cancelled: str | None = None, total: int | None = None) -> dict[str, Any]:
    """The JSON summary: cases, pass rate per gain set, worst case per limited metric (with its
    parameters and gain set), failed cases with their errors."""
    lims = limited_metrics(specs)
    sets = list(dict.fromkeys(r["gain_set"] for r in rows))
    per_set = {}
    for name in sets:
        rs = [r for r in rows if r["gain_set"] == name]
        per_set[name] = {"cases": len(rs), "passed": sum(bool(r["passed"]) for r in rs),
                         "pass_rate": (sum(bool(r["passed"]) for r in rs) / len(rs)) if rs else None,
                         "errors": sum(1 for r in rs if r.get("error"))}
    worst = {}
    for key, (kind, limit) in lims.items():
        for name in sets:
            cands = [r for r in rows if r["gain_set"] == name and not r.get("error") and key in r]
            if not cands:
                continue
            w = max(cands, key=lambda r: _badness(kind, limit, r[key]))
            v = w[key]
            worst.setdefault(key, {})[name] = {
                "value": None if v is None or math.isnan(v) else v, "limit": {kind: limit},
                "case": w["case"], "params": {p: w[p] for p in varied},
                "passed": bool(w.get(key.rsplit(".", 1)[0] + ".passed", False))}
    worst_metric = pick_worst_metric(rows, specs)
    worst_case = None
    if worst_metric is not None:
        kind, limit = lims[worst_metric]
        ok = [r for r in rows if not r.get("error") and worst_metric in r]
        if ok:
            w = max(ok, key=lambda r: _badness(kind, limit, r[worst_metric]))
            worst_case = {"metric": worst_metric, "gain_set": w["gain_set"], "case": w["case"],
                          "value": None if math.isnan(w[worst_metric]) else w[worst_metric],
                          "limit": {kind: limit}, "params": {p: w[p] for p in varied}}
    doc = {"cases": len(rows), "total": total if total is not None else len(rows), "varied": varied,
           "gain_sets": per_set, "worst_metric": worst_metric, "worst_case": worst_case, "worst": worst,
           "errors": [{"case": r["case"], "gain_set": r["gain_set"], "params": {p: r.get(p) for p in varied},
                       "error": r["error"]} for r in rows if r.get("error")]}
    if cancelled:
        doc["cancelled"] = cancelled
    return doc


def pick_worst_metric(rows: list[dict[str, Any]], specs: list[TestSpec]) -> str | None:
    lims = limited_metrics(specs)
    best, best_key = None, None
    ok = [r for r in rows if not r.get("error")]
    for key, (kind, limit) in lims.items():
        vals = [r[key] for r in ok if key in r]
        if not vals:
            continue
        test = key.rsplit(".", 1)[0]
        rate = sum(bool(r.get(f"{test}.passed")) for r in ok if key in r) / len(vals)
        worst_v = max(_badness(kind, limit, v) for v in vals)
        closeness = worst_v / abs(limit) if limit and math.isfinite(worst_v) else (math.inf if kind != "min" else 0)
        if kind == "min" and math.isfinite(worst_v):
            closeness = abs(limit) / max(1e-12, -worst_v) if worst_v < 0 else math.inf
        score = (-rate, closeness)
        if best is None or score > best:
            best, best_key = score, key
    return best_key


def influence(rows: list[dict[str, Any]], metric: str, varied: list[str]) -> list[tuple[str, float]]:
    """Varied parameters by the share of ``metric``'s variance their levels explain (largest first)."""
    ok = [r for r in rows if not r.get("error") and metric in r and math.isfinite(r[metric])]
    if not ok:
        return [(p, 0.0) for p in varied]
    y = np.array([r[metric] for r in ok])
    total = float(np.var(y)) or 1e-300
    out = []
    for p in varied:
        x = np.array([r[p] for r in ok])
        levels = np.unique(x)
        if len(levels) > 12:  # a Latin hypercube: ten bins
            edges = np.quantile(x, np.linspace(0, 1, 11))
            x = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 9)
            levels = np.unique(x)
        means = np.array([y[x == lv].mean() for lv in levels])
        counts = np.array([(x == lv).sum() for lv in levels])
        out.append((p, float(np.sum(counts * (means - y.mean()) ** 2) / len(y) / total)))
    return sorted(out, key=lambda t: -t[1])


def write_table(rows: list[dict[str, Any]], out: Path) -> None:
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    cols = list(dict.fromkeys(k for r in rows for k in r if k != "traceback"))
    data = {c: [r.get(c) for r in rows] for c in cols}
    types = {}
    for c, vals in data.items():
        present = [v for v in vals if v is not None]
        if c in ("gain_set", "error"):
            types[c] = pa.string()
        elif present and all(isinstance(v, bool) for v in present):
            types[c] = pa.bool_()
        elif c == "case":
            types[c] = pa.int64()
        else:
            types[c] = pa.float64()
    table = pa.table({c: pa.array(data[c], type=types[c]) for c in cols})
    pq.write_table(table, out / "cases.parquet")
    pacsv.write_csv(table, out / "cases.csv")


def read_sweep(folder: str | Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows (from ``cases.parquet``) and the summary of a sweep folder; ValueError naming a missing file."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    for name in ("cases.parquet", "summary.json"):
        if not (folder / name).is_file():
            raise ValueError(f"{folder}: not a sweep result (no {name})")
    rows = pq.read_table(folder / "cases.parquet").to_pylist()
    return rows, json.loads((folder / "summary.json").read_text(encoding="utf-8"))


def write_plots(rows: list[dict[str, Any]], specs: list[TestSpec], varied: list[str], out: Path) -> list[Path]:
    """The three PNGs (fewer when nothing varies or nothing was measured)."""
    from matplotlib.figure import Figure

    written: list[Path] = []
    metric = pick_worst_metric(rows, specs)
    sets = list(dict.fromkeys(r["gain_set"] for r in rows))
    ranked = [p for p, _ in influence(rows, metric, varied)] if metric else list(varied)
    axes2 = ranked[:2]
    if axes2:
        fig = Figure(figsize=(4.2 * len(sets), 3.8), layout="constrained")
        for i, name in enumerate(sets):
            ax = fig.add_subplot(1, len(sets), i + 1)
            rs = [r for r in rows if r["gain_set"] == name]
            x = [r[axes2[0]] for r in rs]
            y = [r[axes2[1]] for r in rs] if len(axes2) > 1 else [0.0] * len(rs)
            colours = ["tab:grey" if r.get("error") else ("tab:green" if r["passed"] else "tab:red") for r in rs]
            ax.scatter(x, y, c=colours, s=40, edgecolors="k", linewidths=0.3)
            ax.set_xlabel(axes2[0])
            ax.set_ylabel(axes2[1] if len(axes2) > 1 else "")
            ax.set_title(f"{name}: pass (green) / fail (red)", fontsize=9)
        written.append(_save(fig, out / "passfail.png"))
    if metric and axes2:
        fig = Figure(figsize=(4.4 * len(sets), 3.8), layout="constrained")
        kind, limit = limited_metrics(specs)[metric]
        for i, name in enumerate(sets):
            ax = fig.add_subplot(1, len(sets), i + 1)
            _heatmap(ax, fig, [r for r in rows if r["gain_set"] == name and not r.get("error")], metric, kind,
                     limit, axes2)
            ax.set_title(f"{name}: worst {metric}", fontsize=8)
        written.append(_save(fig, out / "worst_heatmap.png"))
    lims = [k for k in limited_metrics(specs) if any(k in r for r in rows)]
    if lims:
        ncol = min(4, len(lims))
        nrow = math.ceil(len(lims) / ncol)
        fig = Figure(figsize=(3.2 * ncol, 2.4 * nrow), layout="constrained")
        for j, key in enumerate(lims):
            ax = fig.add_subplot(nrow, ncol, j + 1)
            data = [[r[key] for r in rows if r["gain_set"] == s and key in r and math.isfinite(r[key])] for s in sets]
            ax.boxplot([d if d else [math.nan] for d in data], tick_labels=sets)
            kind, limit = limited_metrics(specs)[key]
            ax.axhline(limit, color="tab:red", lw=0.8, ls="--")
            ax.set_title(key, fontsize=7)
            ax.tick_params(labelsize=6)
        written.append(_save(fig, out / "distributions.png"))
    return written


def _heatmap(ax, fig, rows, metric, kind, limit, axes2) -> None:
    px = axes2[0]
    py = axes2[1] if len(axes2) > 1 else None
    xs = sorted({r[px] for r in rows})
    ys = sorted({r[py] for r in rows}) if py else [0.0]
    if len(xs) > 12:
        xs = list(np.quantile([r[px] for r in rows], np.linspace(0, 1, 11)))
    if py and len(ys) > 12:
        ys = list(np.quantile([r[py] for r in rows], np.linspace(0, 1, 11)))
    grid = np.full((len(ys), len(xs)), np.nan)
    # a case without a value (a step that never settles: NaN) is the worst of its cell; the
    # cell is marked, not coloured by the other cases' values
    no_value = np.zeros(grid.shape, dtype=bool)
    for r in rows:
        i = _nearest(ys, r[py]) if py else 0
        j = _nearest(xs, r[px])
        v = r.get(metric, math.nan)
        if v is None or math.isnan(v):
            no_value[i, j] = True
            continue
        v = abs(v) if kind == "abs_max" else v
        cur = grid[i, j]
        if math.isnan(cur) or (v < cur if kind == "min" else v > cur):
            grid[i, j] = v
    grid[no_value] = np.nan
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis_r" if kind == "min" else "viridis",
                   extent=(-0.5, len(xs) - 0.5, -0.5, len(ys) - 0.5))
    if no_value.any():
        yi, xi = np.nonzero(no_value)
        ax.scatter(xi, yi, marker="x", c="tab:red", s=60, linewidths=1.5, label="no value (never settles)")
        ax.legend(loc="upper right", fontsize=6, framealpha=0.8)
    ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs], fontsize=6)
    ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys], fontsize=6)
    ax.set_xlabel(px)
    ax.set_ylabel(py or "")
    fig.colorbar(im, ax=ax, label=f"limit {kind} {limit:g}")


def _nearest(levels, v) -> int:
    return int(np.argmin([abs(v - x) for x in levels]))


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    return path


def write_all(rows, specs, varied, out: str | Path, *, cancelled=None, total=None) -> dict[str, Any]:
    """Table, summary and plots into ``out`` (created); returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows, specs, varied, cancelled=cancelled, total=total)
    if rows:
        write_table(rows, out)
        summary["plots"] = [str(p) for p in write_plots(rows, specs, varied, out)]
    summary["table"] = [str(out / "cases.parquet"), str(out / "cases.csv")]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False, default=_json_default) + "\n",
                                      encoding="utf-8")
    return summary


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)
