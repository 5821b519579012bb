"""Outputs of the experiment: the paper's tables (Markdown, CSV, JSON) and figures (PNG).

Table cells are "ours (paper)" in degrees of RMS joint error over one cycle; rows without a paper
counterpart (LWPR without prior, residual mode, CT on the fast trajectory) show ours only. A
controller whose error in the table is non-finite or above `sweeps.protocol.DIVERGE_DEG` is
flagged: ``status`` ``diverged`` and a ``reason`` in its rows, "DIVERGED" in the Markdown and the
CSV. Files are written atomically (a temporary file, then `os.replace`); JSON is strict (a
non-finite number is written as null).
"""

from __future__ import annotations

import csv
import io
import json
import os
from typing import Any

import numpy as np

from jlwpr._src.io import atomic_file
from sweeps.protocol import DIVERGE_DEG, divergence

PAPER = {
    "table1": {
        "Slow, initial": [1.25, 2.26, 1.74, 0.65, 0.75, 0.80, 1.24],
        "Slow, 90 s": [0.75, 0.94, 0.82, 0.25, 0.38, 0.45, 0.60],
        "Fast, initial": [0.95, 1.20, 1.05, 0.36, 0.50, 0.65, 0.79],
        "Fast, 45 s": [0.82, 1.00, 0.93, 0.35, 0.45, 0.52, 0.68],
        "CT Controller": [1.10, 2.05, 0.95, 0.55, 0.65, 0.62, 0.98],
    },
    "table2": {
        "Slow, initial": [2.57, 4.78, 3.62, 0.95, 0.80, 0.75, 2.25],
        "Slow, 150 s": [0.80, 0.95, 0.80, 0.22, 0.41, 0.44, 0.91],  # sic: the row's mean is 0.60
        "Fast, initial": [2.95, 5.27, 4.16, 1.25, 1.00, 0.94, 2.60],
        "Fast, 60 s": [0.86, 1.10, 0.91, 0.32, 0.48, 0.51, 0.70],
        "CT Controller": [1.10, 2.05, 0.95, 0.55, 0.65, 0.62, 0.98],
    },
}
#: The learner whose rows the paper reports in each table.
PAPER_LEARNER = {"table1": "lwpr-full", "table2": "lwpr-gravity"}
LABELS = {
    "ct": "CT",
    "lwpr-full": "LWPR full prior",
    "lwpr-gravity": "LWPR gravity prior",
    "lwpr-none": "LWPR no prior",
    "lwpr-rbd": "LWPR RBD prior",
    "lwpr-full-residual": "LWPR full prior, residual",
    "lwpr-gravity-residual": "LWPR gravity prior, residual",
}


def table_rows(table: str, results: dict, protocol) -> list[dict[str, Any]]:
    """Rows of one table: the paper's learner first, then the other learners, then CT.

    Args:
      table: ``"table1"`` or ``"table2"``.
      results: controller name -> {"slow": (cycles, n) RMS, "fast": (cycles, n) RMS}.
      protocol: the `sweeps.protocol.Protocol` of the table.
    """
    s, f = protocol.eval_cycles()
    stage = [
        ("Slow, initial", "slow", 0),
        (f"Slow, {protocol.slow_train_s:g} s", "slow", s),
        ("Fast, initial", "fast", 0),
        (f"Fast, {protocol.fast_train_s:g} s", "fast", f),
    ]
    paper = PAPER[table]
    paper_names = list(paper)
    main = PAPER_LEARNER[table]
    learners = [main] + [k for k in results if k != main and k != "ct"]
    reasons = {k: divergence(v, DIVERGE_DEG) for k, v in results.items()}

    def flag(name):
        return dict(status="diverged" if reasons[name] else "ok", reason=reasons[name])

    rows = []
    for name in learners:
        if name not in results:
            continue
        for i, (label, traj, c) in enumerate(stage):
            rms = np.asarray(results[name][traj])[c]
            pv = paper[paper_names[i]] if name == main else None
            rows.append(dict(controller=name, row=label, rms=rms.tolist(), avg=float(rms.mean()),
                             cycle=c, trajectory=traj, paper=pv, **flag(name)))
    if "ct" in results:
        for traj in ("slow", "fast"):
            rms = np.asarray(results["ct"][traj])[0]
            rows.append(dict(controller="ct", row=f"CT Controller ({traj})", rms=rms.tolist(),
                             avg=float(rms.mean()), cycle=0, trajectory=traj,
                             paper=paper["CT Controller"] if traj == "slow" else None,
                             **flag("ct")))
    return rows


def markdown(table: str, rows: list[dict], title: str) -> str:
    """A Markdown table, cells "ours (paper)"."""
    n = len(rows[0]["rms"]) if rows else 6
    head = "| Controller | Stage | " + " | ".join(str(j + 1) for j in range(n)) + " | Avg |"
    sep = "|" + "---|" * (n + 3)
    out = [f"**{title}** (RMS joint error, deg; ours (paper))", "", head, sep]
    for r in rows:
        vals = r["rms"] + [r["avg"]]
        if r["paper"] is not None:
            cells = [f"{v:.2f} ({p:.2f})" for v, p in zip(vals, r["paper"], strict=True)]
        else:
            cells = [f"{v:.2f}" for v in vals]
        label = LABELS.get(r["controller"], r["controller"])
        if r.get("status", "ok") != "ok":
            label += " **DIVERGED**"
        out.append(f"| {label} | {r['row']} | " + " | ".join(cells) + " |")
    flagged = {r["controller"]: r["reason"] for r in rows if r.get("status", "ok") != "ok"}
    if flagged:
        out.append("")
        out += [f"**DIVERGED** {LABELS.get(k, k)}: {v} (limit {DIVERGE_DEG:g} deg)"
                for k, v in flagged.items()]
    return "\n".join(out) + "\n"


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    return obj


def write_text(path: str, text: str) -> None:
    """Write ``path`` atomically (`jlwpr`'s `atomic_file`: a temporary file in the same folder,
    then `os.replace`)."""
    with atomic_file(path, "w") as f:
        f.write(text)


def write_json(path: str, obj) -> None:
    """Strict JSON (non-finite numbers as null), written atomically (`write_text`)."""
    write_text(path, json.dumps(_finite(obj), indent=1, allow_nan=False))


TABLE_FORMATS = ("md", "csv", "json")
"""The files of one table, ``table.md``, ``table.csv`` and ``table.json`` (`write_table`)."""


def write_table(out_dir: str, table: str, rows: list[dict], title: str) -> str:
    """Write ``table.md``, ``table.csv`` and ``table.json``; return the Markdown. The caption
    ``title`` (`sweeps.paper.table_title`: the table and the learning sample's reading) heads
    the Markdown and is the ``caption`` of every row of the JSON and the first column of the
    CSV."""
    os.makedirs(out_dir, exist_ok=True)
    path = {ext: os.path.join(out_dir, f"{table}.{ext}") for ext in TABLE_FORMATS}
    md = markdown(table, rows, title)
    write_text(path["md"], md)
    write_json(path["json"], [dict(r, caption=title) for r in rows])
    n = len(rows[0]["rms"]) if rows else 6
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["caption", "controller", "stage", *[f"j{j + 1}" for j in range(n)], "avg",
                *[f"paper_j{j + 1}" for j in range(n)], "paper_avg", "status", "reason"])
    for r in rows:
        p = r["paper"] if r["paper"] is not None else [""] * (n + 1)
        w.writerow([title, r["controller"], r["row"], *[f"{v:.4f}" for v in r["rms"]],
                    f"{r['avg']:.4f}", *p, r.get("status", "ok").upper(), r.get("reason", "")])
    write_text(path["csv"], buf.getvalue())
    return md


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_asterisk(path: str, desired, curves: dict[str, np.ndarray], title: str = "") -> None:
    """Fig. 2: the task-space asterisk (y-z plane, mm), desired and tracked paths.

    Args:
      desired: (T, 3) desired tool positions (m); curves: label -> (T, 3) tracked positions.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    d = np.asarray(desired) * 1e3
    ax.plot(d[:, 1], d[:, 2], "k-", lw=2.5, alpha=0.35, label="desired")
    styles = ["C3--", "C1-", "C0-", "C2-"]
    for (label, p), st in zip(curves.items(), styles, strict=False):
        p = np.asarray(p) * 1e3
        ax.plot(p[:, 1], p[:, 2], st, lw=1.0, label=label)
    ax.set_xlabel("y (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_aspect("equal")
    ax.set_title(title or "Asterisk in task space")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig_learning_curves(path: str, curves: dict[str, dict], t_cycle: dict[str, float],
                        ct: dict | None = None, title: str = "") -> None:
    """Average RMS per cycle against time (slow then fast), one line per controller."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, traj in zip(axes, ("slow", "fast"), strict=True):
        for name, r in curves.items():
            rms = np.asarray(r[traj]).mean(1)
            t = (np.arange(len(rms)) + 1) * t_cycle[traj]
            ax.plot(t, rms, "o-", ms=3, label=LABELS.get(name, name))
        if ct is not None:
            ax.axhline(np.asarray(ct[traj])[0].mean(), color="k", ls="--", label="CT")
        ax.set_xlabel(f"time on the {traj} trajectory (s)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"{traj} asterisk")
    axes[0].set_ylabel("RMS joint error per cycle, avg (deg)")
    axes[1].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig_rfs(path: str, rfs: dict[str, np.ndarray], dt: float, t_switch: dict[str, float],
            title: str = "") -> None:
    """Number of RFs (mean over the 6 outputs) against time; dotted line: slow -> fast."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (name, n) in enumerate(rfs.items()):
        n = np.asarray(n)
        t = (np.arange(len(n)) + 1) * dt
        ax.plot(t, n.mean(1), color=f"C{i}", label=LABELS.get(name, name))
        if name in t_switch:
            ax.axvline(t_switch[name], color=f"C{i}", ls=":", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RFs per output (mean over joints)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "Receptive fields")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ----------------------------------------------------------------------------- the shape

CLOSE_RATIO = 1.5
"""[ours] "close": the full prior's fast error after training is at most this multiple of its
slow error after training (paper: 0.68 / 0.60 = 1.13)."""
CLEARLY_BEATS_RATIO = 0.95
"""[ours] "clearly outperforms": the gravity prior after Table 2's slow training is at most this
multiple of CT on slow (paper: 0.91 / 0.98 = 0.93 as printed; its joints' mean 0.60 / 0.98 =
0.62)."""
MUCH_WORSE_RATIO = 1.5
"""[ours] "much worse": the gravity prior's first fast cycle is at least this multiple of the full
prior's (paper: 2.60 / 0.79 = 3.3; and the gravity prior's first slow cycle, 2.25 / 1.24 = 1.8)."""


def _paper_avg(table: str, row: str) -> float:
    """The paper's average of a row as printed, except where it is not its joints' mean (Table
    2's "Slow, 150 s" prints 0.91, its joints' mean is 0.60): then the mean."""
    vals = PAPER[table][row]
    mean = float(np.mean(vals[:-1]))
    return mean if abs(vals[-1] - mean) > 0.05 else float(vals[-1])


def _paper_row(table: str, traj: str, trained: bool) -> str:
    names = [k for k in PAPER[table] if k.lower().startswith(traj)]
    return names[1] if trained else names[0]


def _ours(tables: dict, table: str, controller: str, traj: str, trained: bool) -> float | None:
    """The average of a controller's row (None if it is not in the table)."""
    for r in tables.get(table, []):
        if r["controller"] != controller or r["trajectory"] != traj:
            continue
        if controller == "ct" or (r["cycle"] > 0) == trained:
            return float(r["avg"])
    return None


def shape(tables: dict) -> dict[str, dict[str, Any]]:
    """Whether each claim of the paper holds for our tables (docs/experiment.md §6).

    Args:
      tables: table name (``table1``, ``table2``) -> rows of `table_rows` (the ``tables`` of
        ``summary.json``). A row is found by controller, trajectory and whether its cycle is
        the first (``initial``) or a later one (``trained``).

    Returns:
      claim -> ``{"claim": text, "holds": bool or None, "verdict": ..., "ours": {...},
      "paper": {...}}`` (deg or ratios). Table 1 is the full prior's protocol, Table 2 the
      gravity prior's; a comparison of the two priors at one training time uses the table in
      which both had it. ``holds`` is None when one of our numbers is non-finite (a diverged
      controller); claims whose controllers are not in the tables are left out. ``verdict``
      is ``holds``, ``fails``, ``better`` (it fails because ours is better than the paper: a
      claim that the paper's method is worse than CT somewhere, where ours is not, or a fast
      level at the paper's or below that is far from a slow level better still) or ``n/a``
      (`VERDICTS`, counted by `shape_counts`).
    """
    t1, t2, full, grav = "table1", "table2", "lwpr-full", "lwpr-gravity"

    def paper(table, traj, trained):
        return _paper_avg(table, _paper_row(table, traj, trained))

    claims: dict[str, dict[str, Any]] = {}

    def claim(key, text, ours, paper_vals, test, better=None):
        if any(v is None for v in ours.values()):
            return
        ok = all(np.isfinite(v) for v in ours.values())
        holds = bool(test(ours)) if ok else None
        verdict = ("n/a" if holds is None else "holds" if holds else
                   "better" if better is not None and better(ours) else "fails")
        claims[key] = dict(claim=text, holds=holds, verdict=verdict, ours=ours,
                           paper=paper_vals)

    def learns(ctrl, table, traj):
        return ({"initial": _ours(tables, table, ctrl, traj, False),
                 "trained": _ours(tables, table, ctrl, traj, True)},
                {"initial": paper(table, traj, False), "trained": paper(table, traj, True)})

    def lower(d):
        return d["trained"] < d["initial"]

    for ctrl, table, name in ((full, t1, "full"), (grav, t2, "gravity")):
        for traj in ("slow", "fast"):
            claim(f"{name}_learns_{traj}", f"{name} prior: learning lowers the {traj} error "
                  f"({table})", *learns(ctrl, table, traj), lower)
    for traj, table in (("slow", t1), ("fast", t1)):
        claim(f"gravity_starts_worse_{traj}",
              f"the gravity prior starts worse than the full prior on {traj} ({table})",
              {"full": _ours(tables, table, full, traj, False),
               "gravity": _ours(tables, table, grav, traj, False)},
              {"full": paper(t1, traj, False), "gravity": paper(t2, traj, False)},
              lambda d: d["gravity"] > d["full"])
    claim("gravity_needs_longer",
          "the gravity prior needs longer: after the full prior's slow training (table1) it "
          "is still worse",
          {"full": _ours(tables, t1, full, "slow", True),
           "gravity": _ours(tables, t1, grav, "slow", True),
           "gravity_table2": _ours(tables, t2, grav, "slow", True)},
          {"full": paper(t1, "slow", True), "gravity_table2": paper(t2, "slow", True)},
          lambda d: d["gravity"] > d["full"])
    f_slow, ct = _ours(tables, t1, full, "slow", True), _ours(tables, t1, "ct", "slow", False)
    p_ct = _paper_avg(t1, "CT Controller")
    claim("full_beats_ct_slow",
          "after slow training the full prior beats CT on slow (ratio < 1; table1)",
          {"full": f_slow, "ct": ct,
           "ratio": None if None in (f_slow, ct) else f_slow / ct},
          {"full": paper(t1, "slow", True), "ct": p_ct, "ratio": paper(t1, "slow", True) / p_ct},
          lambda d: d["ratio"] < 1.0)
    f_fast = _ours(tables, t1, full, "fast", True)
    claim("full_fast_close_to_slow",
          f"after fast training the full prior is close to its slow level (ratio <= "
          f"{CLOSE_RATIO:g}; table1)",
          {"fast": f_fast, "slow": f_slow,
           "ratio": None if None in (f_fast, f_slow) else f_fast / f_slow},
          {"fast": paper(t1, "fast", True), "slow": paper(t1, "slow", True),
           "ratio": paper(t1, "fast", True) / paper(t1, "slow", True)},
          lambda d: d["ratio"] <= CLOSE_RATIO,
          # the fast level is the paper's or better: the slow level, better still, broke it
          better=lambda d: d["fast"] <= paper(t1, "fast", True))
    g0, f0 = _ours(tables, t2, grav, "fast", False), _ours(tables, t1, full, "fast", False)
    claim("gravity_much_worse_fast",
          f"on fast the gravity prior is much worse than the full prior (first fast cycle, "
          f"gravity's table2 / full's table1 >= {MUCH_WORSE_RATIO:g})",
          {"gravity": g0, "full": f0, "ratio": None if None in (g0, f0) else g0 / f0},
          {"gravity": paper(t2, "fast", False), "full": paper(t1, "fast", False),
           "ratio": paper(t2, "fast", False) / paper(t1, "fast", False)},
          lambda d: d["ratio"] >= MUCH_WORSE_RATIO)
    g_slow, ct2 = _ours(tables, t2, grav, "slow", True), _ours(tables, t2, "ct", "slow", False)
    p_g, p_g_printed = paper(t2, "slow", True), float(PAPER[t2]["Slow, 150 s"][-1])
    claim("gravity_beats_ct_slow",
          f"after slow training the gravity prior clearly outperforms CT on slow (ratio <= "
          f"{CLEARLY_BEATS_RATIO:g}; table2)",
          {"gravity": g_slow, "ct": ct2,
           "ratio": None if None in (g_slow, ct2) else g_slow / ct2},
          {"gravity": p_g, "ct": _paper_avg(t2, "CT Controller"),
           "ratio": p_g / _paper_avg(t2, "CT Controller"),
           "ratio_printed": p_g_printed / _paper_avg(t2, "CT Controller")},
          lambda d: d["ratio"] <= CLEARLY_BEATS_RATIO)
    f_init = _ours(tables, t1, full, "slow", False)
    claim("full_starts_worse_than_ct",
          "the full prior's first slow cycle is not as good as CT (ratio > 1; table1)",
          {"full": f_init, "ct": ct,
           "ratio": None if None in (f_init, ct) else f_init / ct},
          {"full": paper(t1, "slow", False), "ct": p_ct,
           "ratio": paper(t1, "slow", False) / p_ct},
          lambda d: d["ratio"] > 1.0, better=lambda d: d["ratio"] <= 1.0)
    return claims


VERDICTS = ("holds", "fails", "better", "n/a")
"""The verdicts of a claim of `shape`; ``better``: it fails because ours is better."""


def shape_counts(claims: dict[str, dict[str, Any]]) -> dict[str, int]:
    """How many claims of `shape` have each verdict (`VERDICTS`)."""
    got = [_verdict(c) for c in claims.values()]
    return {v: got.count(v) for v in VERDICTS}


def _verdict(c: dict[str, Any]) -> str:
    """A claim's verdict (a claim of an older ``summary.json`` has ``holds`` only)."""
    return c.get("verdict") or {True: "holds", False: "fails", None: "n/a"}[c["holds"]]


def shape_lines(claims: dict[str, dict[str, Any]]) -> list[str]:
    """The verdicts of `shape` as text, one line per claim: ``holds``, ``FAILS``, ``BETTER``
    (it fails because ours is better than the paper) or ``n/a``."""

    def fmt(d):
        return ", ".join(f"{k} {v:.3f}" if v is not None and np.isfinite(v) else f"{k} -"
                         for k, v in d.items())

    word = {"holds": "holds ", "fails": "FAILS ", "better": "BETTER", "n/a": "n/a   "}
    return [f"{word[_verdict(c)]}  {c['claim']}: ours {fmt(c['ours'])}; paper "
            f"{fmt(c['paper'])}" for c in claims.values()]


def shape_count_line(claims: dict[str, dict[str, Any]]) -> str:
    """The summary of `shape_counts`, e.g. ``12 claims: 8 hold, 3 fail, 1 better (fails
    because ours is better than the paper), 0 n/a``."""
    n = shape_counts(claims)
    return (f"{len(claims)} claims: {n['holds']} hold, {n['fails']} fail, {n['better']} better "
            f"(fails because ours is better than the paper), {n['n/a']} n/a")
