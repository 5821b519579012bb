"""The files and figures of a finished sweep (`sweeps.grid` writes them to ``--out``).

- ``sweep.csv``: one row per configuration, scalar columns (per-curve lists only in the JSON);
- ``sweep.json``: the task, the base settings, timings, every row, the best and the default row;
- ``best_config.json``: the best configuration as a settings file for
  ``python -m sweeps.paper --config``;
- ``heatmap_<controller>.png``: the score over (init_D, init_alpha), one panel per w_gen (the minimum
  over the other axes; grey: diverged); a scatter for random searches;
- ``sensitivity.png``: every stage's initial and trained error against every swept axis.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from sweeps.report import _plt
from sweeps.settings import init_D_label, init_D_value
from sweeps.sweep.space import row_config, settings_for

GRID_MAX = 10  #: at most this many distinct values per axis for a heatmap (else a scatter).


def controller_of(row: dict) -> str:
    """A row's controller as ``--controllers`` names it (``full``, ``full-residual``)."""
    from sweeps.cli import controller_name

    return controller_name(row["prior"], row.get("mode", "taylor"))


def _scalar_columns(rows: Sequence[dict]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k, v in r.items():
            if k not in cols and not isinstance(v, list | dict) and k not in ("key", "digest"):
                cols.append(k)
    return ["init_D"] + [c for c in cols if c != "init_D"]


def write_csv(path: str, rows: Sequence[dict]) -> None:
    """The rows' scalar columns (init_D as ``q:qd:qdd`` or a number)."""
    cols = _scalar_columns(rows)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({**r, "init_D": init_D_label(r["init_D"])})


def write_results(out: str, result, base_settings, best: dict | None,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``sweep.csv``, ``sweep.json`` and ``best_config.json``; return the JSON summary."""
    rows = result.rows
    write_csv(os.path.join(out, "sweep.csv"), rows)
    default = next((r for r in rows if r.get("default")), None)
    summary = dict(
        meta=result.meta, n_configs=len(rows), n_computed=result.n_computed,
        n_diverged=sum(r["status"] != "ok" for r in rows), compile_s=result.compile_s,
        run_s=result.run_s, best=best, default=default, rows=rows, **(extra or {}),
    )
    if best is not None:
        s = settings_for(base_settings, row_config(best))
        with open(os.path.join(out, "best_config.json"), "w") as f:
            json.dump(s.to_dict(), f, indent=1)
        summary["best_config"] = s.to_dict()
    with open(os.path.join(out, "sweep.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def _axis_value(r: dict, axis: str) -> float:
    """A row's value on an axis (per-block init_D: the geometric mean of its three values)."""
    v = r[axis]
    return _geometric_mean(v) if isinstance(v, list | tuple) else float(v)


def _geometric_mean(v) -> float:
    return float(np.exp(np.mean(np.log(v))))


def fig_heatmaps(path: str, rows: Sequence[dict], units: str, title: str = "") -> None:
    """Score over (init_D, init_alpha) per w_gen; a log-log scatter if the axes are not a grid."""
    plt = _plt()
    from matplotlib.colors import LogNorm

    wgens = sorted({r["w_gen"] for r in rows})
    ds = sorted({init_D_label(r["init_D"]) for r in rows}, key=lambda s: _d_sort(s))
    alphas = sorted({r["init_alpha"] for r in rows})
    scores = [r["score"] for r in rows if r["score"] is not None]
    norm = LogNorm(min(scores), max(scores)) if scores and min(scores) > 0 else None
    is_grid = len(ds) <= GRID_MAX and len(alphas) <= GRID_MAX and len(wgens) <= GRID_MAX
    if not is_grid:
        wgens = [None]
    fig, axes = plt.subplots(1, len(wgens), figsize=(3.6 * len(wgens) + 2.5, 3.8), squeeze=False,
                             sharey=True)
    im = None
    for n, (ax, wg) in enumerate(zip(axes[0], wgens, strict=True)):
        if not is_grid:
            ok = [r for r in rows if r["score"] is not None]
            bad = [r for r in rows if r["score"] is None]
            im = ax.scatter([r["init_alpha"] for r in ok], [_axis_value(r, "init_D") for r in ok],
                            c=[r["score"] for r in ok], norm=norm, cmap="viridis", s=25)
            ax.scatter([r["init_alpha"] for r in bad], [_axis_value(r, "init_D") for r in bad],
                       marker="x", color="0.5", s=25, label="diverged")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_ylabel("init_D (geometric mean)")
            ax.set_title("random search")
        else:
            z = np.full((len(ds), len(alphas)), np.nan)
            seen = np.zeros_like(z, dtype=bool)
            for r in rows:
                if r["w_gen"] != wg:
                    continue
                i, j = ds.index(init_D_label(r["init_D"])), alphas.index(r["init_alpha"])
                seen[i, j] = True
                if r["score"] is not None and not (z[i, j] <= r["score"]):
                    z[i, j] = r["score"]
            im = ax.imshow(np.ma.masked_invalid(z), norm=norm, cmap="viridis", origin="lower",
                           aspect="auto")
            for i, j in zip(*np.nonzero(seen & np.isnan(z)), strict=True):
                ax.text(j, i, "×", ha="center", va="center", color="0.45", fontsize=14)
            for i, j in zip(*np.nonzero(np.isfinite(z)), strict=True):
                ax.text(j, i, f"{z[i, j]:.3g}", ha="center", va="center", fontsize=7,
                        color="w" if norm is None or norm(z[i, j]) < 0.6 else "k")
            ax.set_xticks(range(len(alphas)), [f"{a:g}" for a in alphas])
            ax.set_yticks(range(len(ds)), ds)
            if n == 0:
                ax.set_ylabel("init_D (q:qd:qdd)")
            ax.set_title(f"w_gen = {wg:g}")
        ax.set_xlabel("init_alpha")
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), label=f"trained error ({units}), min over others")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _d_sort(label: str) -> float:
    return _geometric_mean(init_D_value(label))


def fig_sensitivity(path: str, rows: Sequence[dict], stages: Sequence[str], units: str,
                    axes_names: Sequence[str] = ("w_gen", "init_D", "init_alpha", "penalty",
                                                 "kappa")) -> None:
    """Every stage's initial and trained error against every swept axis (dots: configurations;
    line: the minimum over the other axes at each value)."""
    plt = _plt()
    ok = [r for r in rows if r["score"] is not None]
    swept = [a for a in axes_names if len({init_D_label(r[a]) if a == "init_D" else r[a]
                                           for r in rows}) > 1]
    if not swept or not ok:
        swept = swept or ["w_gen"]
    metrics = [(s, lab) for s in stages for lab in ("initial", "trained")]
    fig, axes = plt.subplots(len(metrics), len(swept), squeeze=False,
                             figsize=(3.3 * len(swept) + 0.5, 2.4 * len(metrics) + 0.5))
    for i, (s, lab) in enumerate(metrics):
        key = f"{s}_{lab}_avg"
        for j, a in enumerate(swept):
            ax = axes[i, j]
            x = np.array([_axis_value(r, a) for r in ok])
            y = np.array([r[key] for r in ok])
            ax.scatter(x, y, s=10, alpha=0.45)
            if len(ok):
                ux = np.unique(x)
                if len(ux) <= GRID_MAX:
                    ax.plot(ux, [y[x == u].min() for u in ux], "C3.-", lw=1.2, label="best")
            ax.set_xscale("log")
            if len(y) and np.all(y > 0):
                ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            if i == len(metrics) - 1:
                ax.set_xlabel(a + (" (geom. mean)" if a == "init_D" else ""))
            if j == 0:
                ax.set_ylabel(f"{s} {lab} ({units})")
    fig.suptitle("Sensitivity of each stage's error to each hyperparameter")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def top_table(rows: Sequence[dict], stages: Sequence[str], units: str, k: int = 5) -> str:
    """A Markdown table of the ``k`` best rows and the default row."""
    ranked = sorted((r for r in rows if r["score"] is not None), key=lambda r: r["score"])[:k]
    default = [r for r in rows if r.get("default") and r not in ranked]
    cols = [f"{s}_{lab}_avg" for s in stages for lab in ("initial", "trained")]
    head = ["rank", "controller", "w_gen", "init_D", "init_alpha", "penalty", "kappa"] + cols + [
        "RFs", "score"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n, r in [(str(i + 1), r) for i, r in enumerate(ranked)] + [("default", r)
                                                                   for r in default]:
        if r.get("default") and n != "default":
            n += " (default)"
        vals = [n, controller_of(r), f"{r['w_gen']:g}", init_D_label(r["init_D"]),
                f"{r['init_alpha']:g}", f"{r['penalty']:g}", f"{r['kappa']:g}"]
        vals += [f"{r[c]:.4g}" for c in cols] + [str(r["rfs_total"]),
                                                 "-" if r["score"] is None else f"{r['score']:.4g}"]
        lines.append("| " + " | ".join(vals) + " |")
    return f"Errors in {units}; score = mean trained error over the stages.\n\n" + "\n".join(lines)
