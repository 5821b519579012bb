"""Resumable results: the folder of a sweep, its lock and its ``sweep.jsonl``.

Rows are appended to ``sweep.jsonl`` after every chunk, each with the digest of the task and the
base settings (`meta_of`, also in ``sweep_meta.json``); a rerun skips the configurations already
there and refuses rows of another digest. Every rewrite is atomic; `sweep_lock` keeps a second
sweep out of the folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
from typing import Any

from sweeps.experiment import Experiment
from sweeps.report import write_text
from sweeps.settings import InputError
from sweeps.sweep.task import Task

ROWS_NAME = "sweep.jsonl"
META_NAME = "sweep_meta.json"
LOCK_NAME = "sweep.lock"


def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def meta_of(exp: Experiment, task: Task) -> dict[str, Any]:
    """What must match for a results file to be resumed: the task and the base settings.

    ``digest`` (of both) is stored in every row of ``sweep.jsonl`` as well.
    """
    s, t = exp.settings.to_dict(), task.to_dict()
    meta = dict(task=t, settings=s, settings_digest=_digest(s),
                digest=_digest(dict(task=t, settings=s)), units=task.units)
    return json.loads(json.dumps(meta))  # as read back from the file


def _refuse(where: str, what: str) -> InputError:
    return InputError(f"{where}: {what}; pass fresh=True (--fresh) or another output folder")


def read_rows(path: str, digest: str | None = None) -> list[dict[str, Any]]:
    """Rows of a ``sweep.jsonl`` (a torn last line from an interruption is ignored).

    Raises:
      InputError: naming the file and line, on a line that is not a row (except a torn last
        one), or, if ``digest`` is given, a row of another digest (other settings or task).
    """
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        where = f"{path}, line {i + 1}"
        try:
            r = json.loads(line)
        except json.JSONDecodeError as err:
            if i == len(lines) - 1:
                continue  # torn by an interruption mid-write
            raise _refuse(where, f"not a results row (invalid JSON: {err.msg})") from None
        if not isinstance(r, dict) or not isinstance(r.get("key"), str):
            raise _refuse(where, "not a results row (a JSON object with a 'key')")
        if digest is not None and r.get("digest") != digest:
            what = ("a row without a settings digest, computed under settings that cannot be "
                    "known" if "digest" not in r else
                    f"a row computed under other settings or another task (digest "
                    f"{r['digest']}; this sweep's is {digest})")
            raise _refuse(where, what)
        rows.append(r)
    return rows



@contextlib.contextmanager
def sweep_lock(out: str):
    """Hold an exclusive lock on ``out/sweep.lock`` (`fcntl.flock`, released on exit or death).

    Raises:
      InputError: if another sweep holds it.
    """
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, LOCK_NAME)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise InputError(f"another sweep is writing {out} (process {holder} holds {path}); "
                             "wait for it to finish or use another output folder") from None
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield path
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def open_results(out: str, meta: dict[str, Any], fresh: bool = False) -> dict[str, dict]:
    """Prepare the folder ``out`` for a sweep of ``meta`` (`meta_of`); its finished rows by key.

    Removes the old results if ``fresh``; writes ``sweep_meta.json``; drops a torn last line of
    ``sweep.jsonl``. Every write is atomic. Call it holding `sweep_lock`, in the writing process.

    Raises:
      InputError: if ``out`` holds the results of another task or base settings (the meta file
        or any row's digest), or a line that is not a row (`read_rows`).
    """
    meta_path, rows_path = os.path.join(out, META_NAME), os.path.join(out, ROWS_NAME)
    if fresh:
        for p in (meta_path, rows_path):
            if os.path.exists(p):
                os.remove(p)
    if os.path.exists(meta_path):
        try:
            with open(meta_path) as f:
                old = json.load(f)
        except json.JSONDecodeError as err:
            raise _refuse(meta_path, f"not valid JSON ({err.msg})") from None
        diff = [k for k in ("task", "settings") if old.get(k) != meta[k]]
        if diff:
            raise _refuse(out, f"it holds a sweep with a different {' and '.join(diff)}")
    rows = read_rows(rows_path, meta["digest"])
    if not os.path.exists(meta_path):
        write_text(meta_path, json.dumps(meta, indent=1))
    if rows:  # drop a torn last line, if any
        with open(rows_path) as f:
            n_lines = sum(1 for line in f if line.strip())
        if n_lines != len(rows):
            write_text(rows_path, "".join(json.dumps(r) + "\n" for r in rows))
    return {r["key"]: r for r in rows}


def append_rows(out: str, rows: list[dict[str, Any]]) -> None:
    """Append ``rows`` to ``out/sweep.jsonl``, one JSON line each."""
    with open(os.path.join(out, ROWS_NAME), "a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))
