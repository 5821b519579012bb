"""Row scoring: a configuration's results row and the best row of a sweep.

Per stage, "initial" is the first cycle's error and "trained" the last one's; the score of a
configuration is the mean over stages of the trained error averaged over the joints. A
configuration whose error is non-finite or above the task's limit is flagged (``status``
``diverged`` and a ``reason``, `sweeps.protocol.divergence`) and has no score; lanes of a vmap
are independent, so it does not affect the others.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sweeps.protocol import divergence
from sweeps.sweep.space import config_key
from sweeps.sweep.task import Metrics, Task


def make_row(cfg: dict[str, Any], m: Metrics, task: Task) -> dict[str, Any]:
    """One results row: the configuration, per-stage errors, RF counts, status and reason."""
    row: dict[str, Any] = dict(key=config_key(cfg), **cfg)
    if isinstance(row.get("init_D"), tuple):
        row["init_D"] = list(row["init_D"])  # as read back from the JSONL file
    trained = []
    for s in task.stages:
        c = np.asarray(m.curves[s], dtype=np.float64)
        for label, k in (("initial", 0), ("trained", c.shape[0] - 1)):
            for j, v in enumerate(c[k]):
                row[f"{s}_{label}_j{j + 1}"] = float(v)
            row[f"{s}_{label}_avg"] = float(np.mean(c[k]))
        row[f"{s}_curve"] = [float(v) for v in c.mean(1)]
        trained.append(row[f"{s}_trained_avg"])
    reason = divergence({s: m.curves[s] for s in task.stages}, task.limit, task.units)
    status = "diverged" if reason else "ok"
    rfs = np.asarray(m.rfs)
    for j, v in enumerate(rfs):
        row[f"rfs_j{j + 1}"] = int(v)
    row["rfs_total"] = int(rfs.sum())
    row["refused_total"] = int(np.asarray(m.refused).sum())
    score = float(np.mean(trained))
    row["score"] = score if status == "ok" and math.isfinite(score) else None
    row["status"], row["reason"] = status, reason
    return row


def best_row(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The non-diverged row with the lowest score (None if all diverged)."""
    ok = [r for r in rows if r.get("score") is not None]
    return min(ok, key=lambda r: r["score"]) if ok else None
