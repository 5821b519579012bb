"""Bad input and faults in `sweeps` (issues 15 and 37): each is refused or flagged in plain words,
before any work, and nothing else changes. A catalogue: every case is (input, expected error or
flag).

Fast cases call the validation and file functions directly (Ctrl-C by a SIGINT to this process,
the controllers faked); one Ctrl-C of ``python -m sweeps.paper`` in a fresh interpreter (about
11 s) runs by default; the closed-loop run of `sweeps.paper` is ``slow``, two Ctrl-C's of the
command and the two-process sweep are ``integration`` (excluded by default).
"""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from sweeps import grid, paper
from sweeps import protocol as proto
from sweeps import sweep as sw
from sweeps.settings import InputError, Settings
from tests.subprocess_run import ROOT

# ----------------------------------------------------------------------------- settings

#: (settings file content, words the error must contain)
BAD_SETTINGS = [
    ({"kappa": 0}, "kappa must be finite and > 0, got 0"),
    ({"kappa": -1}, "kappa must be finite and > 0, got -1"),
    ({"zeta": -1}, "zeta must be finite and > 0"),
    ({"omega": 0.0}, "omega must be finite and > 0"),
    ({"omega": float("inf")}, "omega must be finite and > 0"),
    ({"omega": [5, 6]}, "omega must be a number, got [5, 6] (a list)"),
    ({"model_scale": True}, "model_scale must be a number"),
    ({"capacity": "400"}, "capacity must be a whole number, got '400' (a str)"),
    ({"capacity": 400.5}, "capacity must be a whole number"),
    ({"capacity": 1}, "capacity must be >= 2"),
    ({"capacity": 400, "active_size": 500}, "active_size (500) must be <= capacity (400)"),
    ({"max_reg": 19}, "max_reg must be <= 18"),
    ({"dtype": "float16"}, "dtype must be one of"),
    ({"omga": 5.0}, "unknown setting(s) ['omga']"),
    ({"lwpr": 3}, "lwpr must be an object"),
    ({"lwpr": {"wgen": 0.1}}, "unknown LWPR hyperparameter(s) ['wgen']"),
    ({"lwpr": {"w_gen": "0.1"}}, "lwpr.w_gen must be a number (or a list of numbers), got '0.1'"),
    ({"lwpr": {"init_D": [1.0, 2.0]}}, "init_D must be a scalar, 3 block values"),
    ({"lwpr": {"w_gen": 1.5}}, "w_gen must lie in (0.0, 1.0)"),  # a range: Settings.check
    ({"lwpr": {"init_alpha": -1.0}}, "init_alpha"),
    ([1, 2], "settings must be a JSON object"),
]


def _write(tmp_path, obj, name="settings.json"):
    path = tmp_path / name
    path.write_text(json.dumps(obj))
    return str(path)


@pytest.mark.parametrize("obj, words", BAD_SETTINGS, ids=[w[:40] for _, w in BAD_SETTINGS])
def test_bad_setting_is_refused_in_plain_words(tmp_path, obj, words):
    path = _write(tmp_path, obj)
    with pytest.raises(InputError) as err:
        Settings.from_json(path).check(path)
    assert words in str(err.value) and path in str(err.value)
    assert Settings.from_dict({}) == Settings()  # the defaults are unchanged and valid
    assert Settings().check() == Settings()


def test_unreadable_settings_file_is_named(tmp_path):
    (tmp_path / "bad.json").write_text('{"omega": 5,')
    with pytest.raises(InputError, match="bad.json is not valid JSON"):
        Settings.from_json(str(tmp_path / "bad.json"))
    with pytest.raises(InputError, match="cannot read the settings file"):
        Settings.from_json(str(tmp_path / "missing.json"))


@pytest.fixture
def no_work(monkeypatch):
    """Building the experiment (the first real work) fails the test; process settings stay."""
    import dynamics.runtime
    import sweeps.experiment

    def work(*a, **k):
        raise AssertionError("work started before the input was validated")

    monkeypatch.setattr(sweeps.experiment, "experiment", work)
    monkeypatch.setattr(dynamics.runtime, "configure", lambda **k: None)
    monkeypatch.setattr(dynamics.runtime, "host_devices", lambda n: None)


@pytest.mark.parametrize("obj, words", BAD_SETTINGS[:8] + BAD_SETTINGS[13:17],
                         ids=[w[:40] for _, w in BAD_SETTINGS[:8] + BAD_SETTINGS[13:17]])
@pytest.mark.parametrize("command", ["paper", "grid"])
def test_commands_refuse_bad_settings_before_any_work(tmp_path, capsys, no_work, command, obj,
                                                      words):
    path, out = _write(tmp_path, obj), tmp_path / "out"
    if command == "paper":
        rc = paper.main(["--protocol", "smoke", "--config", path, "--out", str(out), "--no-progress"])
    else:
        rc = grid.main(["--task", "stream", "--protocol", "smoke", "--config", path,
                        "--out", str(out), "--cpu-devices", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and f"python -m sweeps.{command}: error:" in err
    assert not out.exists()  # nothing written


# ----------------------------------------------------------------------------- paper: folder


#: case: (--controllers, --jobs, words of the error); "under a file": --out under a file
PAPER_ARGS = {
    "under a file": ("full", "1", "cannot write the results folder {out}"),
    "controller": ("full,ful-residual", "1", "unknown controller 'ful-residual'"),
    "no controller": (",", "1", "no controller in --controllers: expected comma-separated"),
    "jobs": ("full", "0", "--jobs must be >= 1, got 0"),
}


@pytest.mark.parametrize("case", list(PAPER_ARGS))
def test_paper_refuses_bad_output_or_controller_before_any_work(tmp_path, capsys, no_work, case):
    (tmp_path / "file").write_text("x")
    out = str(tmp_path / ("file" if case == "under a file" else "") / "res")
    ctrl, jobs, words = PAPER_ARGS[case]
    rc = paper.main(["--protocol", "smoke", "--out", out, "--controllers", ctrl, "--jobs", jobs,
                     "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and words.format(out=out) in err, err
    assert (tmp_path / "file").read_text() == "x" and not (tmp_path / "res").exists()


def test_paper_creates_the_output_folder_before_any_work(tmp_path, no_work):
    out = tmp_path / "a" / "b"
    args = paper.parse_args(["--protocol", "smoke", "--out", str(out), "--no-progress"])
    with pytest.raises(AssertionError, match="work started"):
        paper.run(args)
    assert out.is_dir() and os.listdir(out) == ["summary.json"]  # the write check left nothing
    assert json.loads((out / "summary.json").read_text())["complete"] is False


# ----------------------------------------------------------------------------- paper: interrupts

#: the files of an earlier run of ``sweeps.paper`` in its folder, besides ``summary.json``
EARLIER_RUN = [f"table{i}.{ext}" for i in (1, 2) for ext in ("md", "csv", "json")] + [
    "fig2_asterisk.png", "learning_curves_table1.png", "learning_curves_table2.png", "rfs.png"]
PAPER_ARGV = ["--protocol", "smoke", "--plant", "native", "--jobs", "1", "--no-figures"]


def _earlier_run(out):
    """A folder holding a complete earlier run, and a file of the user's."""
    out.mkdir()
    for name in EARLIER_RUN:
        (out / name).write_text("earlier run")
    (out / "summary.json").write_text(json.dumps(
        {"complete": True, "protocol": "quick", "controllers": ["ct", "lwpr-full"]}))
    (out / "notes.txt").write_text("the user's")


def _this_run(out, controllers, protocol="smoke"):
    """``summary.json`` describes the run in progress; the earlier run's files are gone."""
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["protocol"] == protocol and s["done"] == []
    assert s["controllers"] == controllers and s["settings"]["friction"] == "rtb"
    assert sorted(os.listdir(out)) == ["notes.txt", "summary.json"]
    assert (out / "notes.txt").read_text() == "the user's"


def test_paper_folder_describes_the_run_in_progress_from_its_start(tmp_path, capsys, no_work,
                                                                  monkeypatch):
    """Interrupted before its first controller (while the experiment is built), a run in the
    folder of a complete earlier run leaves its own summary (complete: false), not the earlier
    one's, and none of the earlier run's tables and figures; the user's files stay."""
    import sweeps.experiment

    def interrupted(settings):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweeps.experiment, "experiment", interrupted)
    out = tmp_path / "res"
    _earlier_run(out)
    rc = paper.main([*PAPER_ARGV, "--controllers", "none", "--out", str(out), "--no-progress"])
    assert rc == 130 and "(summary.json: complete false)" in capsys.readouterr().err
    _this_run(out, ["ct", "lwpr-none"])


def _fake_experiment(settings):
    """What `sweeps.paper.run` reads of an experiment besides the controllers' runs."""
    import types

    return types.SimpleNamespace(settings=settings, norm_in=np.ones(18), norm_out=np.ones(6),
                                 gains=types.SimpleNamespace(kp=np.ones(6), kd=np.ones(6)))


def test_paper_ctrl_c_cancels_the_queued_controllers(tmp_path, capsys, no_work, monkeypatch):
    """Ctrl-C (SIGINT) while the first of four controllers compiles (``--jobs 1``): the three
    queued ones never start, `main` returns 130 at once and, since the compilation cannot be
    cancelled, ends the process without waiting for it (`sweeps.paper.end_process`)."""
    import sweeps.experiment

    started, compiled, ended = [], threading.Event(), []

    def compile_and_run(exp, cfg, protocols, bar, stop=None):
        started.append(cfg.name)
        if len(started) == 1:
            time.sleep(0.5)  # the others are queued
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C: to the main thread
            compiled.wait(10)  # a compilation XLA cannot cancel
        raise KeyboardInterrupt  # the first chunk sees the stop

    monkeypatch.setattr(sweeps.experiment, "experiment", _fake_experiment)
    monkeypatch.setattr(paper, "run_controller", compile_and_run)
    monkeypatch.setattr(paper, "end_process", ended.append, raising=False)
    out = tmp_path / "res"
    _earlier_run(out)
    before, t0 = set(threading.enumerate()), time.monotonic()
    try:
        rc = paper.main([*PAPER_ARGV, "--controllers", "full,gravity,none", "--out", str(out),
                         "--no-progress"])
        took = time.monotonic() - t0
    finally:
        compiled.set()
    assert rc == 130 and ended == [130] and took < 5, (ended, took)
    for t in set(threading.enumerate()) - before:  # what the process would wait for at exit
        if not t.daemon:
            t.join(10)
    assert started == ["ct"]
    assert "(summary.json: complete false)" in capsys.readouterr().err
    _this_run(out, ["ct", "lwpr-full", "lwpr-gravity", "lwpr-none"])


def test_paper_second_ctrl_c_ends_the_process_at_once(monkeypatch):
    """While the controllers run (`sweeps.paper.ctrl_c`), the first SIGINT stops them and
    raises KeyboardInterrupt; the second ends the process with 130 (`end_process`), whatever
    the process was waiting for; afterwards Python's handler is back."""
    ended = []
    monkeypatch.setattr(paper, "end_process", ended.append)
    stop, lock = threading.Event(), threading.RLock()
    with paper.ctrl_c(stop, lock):
        for press in (1, 2):
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
            assert stop.is_set() and ended == [130] * (press - 1)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.parametrize("presses", [1, pytest.param(2, marks=pytest.mark.integration)])
def test_paper_command_stops_at_ctrl_c_within_seconds(tmp_path, presses):
    """``python -m sweeps.paper`` in a fresh interpreter, interrupted (SIGINT, once or twice
    0.3 s apart) as soon as its first of four controllers compiles (``--jobs 1``): it exits
    with 130 within seconds (it took two minutes, the queued controllers compiling, and a
    second Ctrl-C killed it with SIGSEGV or SIGABRT), without a crash, its folder describing
    this run."""
    out = tmp_path / "res"
    _earlier_run(out)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    log = tmp_path / "stdout"
    # a child inherits an ignored SIGINT, a handler is reset to Python's: the command's own
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with open(log, "w") as f:
            p = subprocess.Popen([sys.executable, "-m", "sweeps.paper", *PAPER_ARGV,
                                  "--controllers", "full,gravity,none", "--out", str(out)],
                                 env=env, cwd=ROOT, stdout=f, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    try:
        t0 = time.monotonic()
        while "4 controllers, 1 at a time" not in log.read_text():  # the progress bar
            assert p.poll() is None and time.monotonic() - t0 < 300, p.stderr.read()[-3000:]
            time.sleep(0.05)
        t0 = time.monotonic()
        for _ in range(presses):
            p.send_signal(signal.SIGINT)
            time.sleep(0.3)
        err = p.communicate(timeout=60)[1]
        took = time.monotonic() - t0
    finally:
        p.kill()
    assert p.returncode == 130 and took < 5, (p.returncode, took, err[-3000:])
    for crash in ("Traceback", "terminate called", "FATAL", "Fatal Python error"):
        assert crash not in err, err[-3000:]
    assert "(summary.json: complete false)" in err
    _this_run(out, ["ct", "lwpr-full", "lwpr-gravity", "lwpr-none"])


# ----------------------------------------------------------------------------- paper: divergence


def _results(rms_full, rms_ct=0.5):
    """Synthetic results of CT and the full-prior learner on the smoke protocol."""
    r = {}
    for p in proto.PROTOCOLS["smoke"]:
        s, f = p.n_cycles()
        r[p.name] = {
            "ct": {"slow": np.full((1, 6), rms_ct), "fast": np.full((1, 6), rms_ct)},
            "lwpr-full": {"slow": np.full((s, 6), rms_full), "fast": np.full((f, 6), 0.4)},
            "lwpr-none": {"slow": np.full((s, 6), 0.9), "fast": np.full((f, 6), 0.8)},
        }
    return r


#: (RMS of the full-prior learner's slow cycles, of CT; expected diverged controllers)
DIVERGENCE = [
    (0.6, 0.5, {}),
    (float("nan"), 0.5, {"lwpr-full": "non-finite error in slow cycle 0"}),
    (float("inf"), 0.5, {"lwpr-full": "non-finite error in slow cycle 0"}),
    (54.0, 0.5, {"lwpr-full": "error 54 deg > 30 in slow cycle 0"}),
    (0.6, float("nan"), {"ct": "non-finite error in slow cycle 0"}),
]


@pytest.mark.parametrize("full, ct, expected", DIVERGENCE,
                         ids=["ok", "nan", "inf", "54 deg", "ct nan"])
def test_diverged_controller_is_flagged_everywhere(tmp_path, capsys, full, ct, expected):
    protocols = proto.PROTOCOLS["smoke"]
    summary = {"timing": {}, "total_wall_s": 0.0}
    mds = paper.write_outputs(str(tmp_path), protocols, _results(full, ct), summary)
    assert {k: v.split(": ", 1)[1] for k, v in summary["diverged"].items()} == expected
    on_disk = json.loads((tmp_path / "summary.json").read_text(),
                         parse_constant=lambda c: pytest.fail(f"{c} in summary.json"))
    assert on_disk["diverged"] == summary["diverged"]
    for p, md in zip(protocols, mds, strict=True):
        rows = json.loads((tmp_path / f"{p.name}.json").read_text(),
                          parse_constant=lambda c: pytest.fail(f"{c} in a table"))
        csv = (tmp_path / f"{p.name}.csv").read_text().splitlines()
        assert csv[0].endswith(",status,reason") and len(csv) == 1 + len(rows)
        for r, line in zip(rows, csv[1:], strict=True):
            flagged = r["controller"] in expected
            assert r["status"] == ("diverged" if flagged else "ok")
            assert r["reason"] == expected.get(r["controller"], "")
            assert (",DIVERGED," in line) == flagged
        assert ("**DIVERGED**" in md) == bool(expected)
        assert (tmp_path / f"{p.name}.md").read_text() == md
    paper.print_summary(dict(summary, markdown=mds))
    out = capsys.readouterr().out
    assert all(f"DIVERGED: {k}: " in out for k in expected)
    assert paper.exit_status(summary) == (1 if expected else 0)
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]  # atomic writes left nothing


@pytest.mark.slow
def test_paper_run_flags_divergence_and_keeps_finished_controllers(tmp_path, monkeypatch):
    """omega = 500 rad/s makes CT diverge at 400 Hz; an interruption during the next controller
    keeps CT's tables and summary (complete: false); run to the end, the exit status is 1.
    One controller at a time (``--jobs 1``), so that the third stage is the learner's."""
    path, out = _write(tmp_path, {"omega": 500.0}), tmp_path / "res"
    calls, run_stage = [], proto.run_stage

    def interrupt_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:  # CT runs two stages; the third is the learner's
            raise KeyboardInterrupt
        return run_stage(*a, **k)

    import dynamics.runtime

    monkeypatch.setattr(dynamics.runtime, "configure", lambda **k: None)
    monkeypatch.setattr(proto, "run_stage", interrupt_third)
    argv = ["--protocol", "smoke", "--plant", "native", "--controllers", "none", "--config", path,
            "--out", str(out), "--no-figures", "--no-progress", "--jobs", "1"]
    assert paper.main(argv) == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["done"] == ["ct"] and "ct" in s["diverged"]
    assert "CT **DIVERGED**" in (out / "table1.md").read_text()
    monkeypatch.setattr(proto, "run_stage", run_stage)
    loop_configs = paper.loop_configs  # CT alone (an empty --controllers is refused), to the end
    monkeypatch.setattr(paper, "loop_configs", lambda *a: loop_configs(*a)[:1])
    assert paper.main(argv) == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is True and s["diverged"] == {"ct": s["diverged"]["ct"]}


# ----------------------------------------------------------------------------- sweep files

META = dict(task={"kind": "stream"}, settings={"kappa": 1.0}, digest="a" * 12)
OTHER = dict(META, settings={"kappa": 2.0}, digest="b" * 12)


def _row(key, digest=META["digest"]):
    r = {"key": key, "score": 1.0}
    return r if digest is None else dict(r, digest=digest)


def _line(r):
    return json.dumps(r) + "\n"


#: (files in the folder, words of the error (None: accepted), rows read back)
RESULTS_FILES = [
    ({"sweep.jsonl": _line(_row("a")) + _line(_row("b"))}, None, ["a", "b"]),
    ({"sweep.jsonl": _line(_row("a", "b" * 12))},
     "line 1: a row computed under other settings or another task (digest bbbbbbbbbbbb", None),
    ({"sweep.jsonl": _line(_row("a", None))}, "line 1: a row without a settings digest", None),
    ({"sweep.jsonl": _line(_row("a")) + _line(_row("b", "b" * 12)),
      "sweep_meta.json": json.dumps(META)}, "line 2: a row computed under other settings", None),
    ({"sweep.jsonl": _line(_row("a")) + "garbage\n" + _line(_row("b"))},
     "sweep.jsonl, line 2: not a results row (invalid JSON", None),
    ({"sweep.jsonl": _line(_row("a")) + "[1, 2]\n"}, "line 2: not a results row (a JSON object",
     None),
    ({"sweep.jsonl": _line(_row("a")), "sweep_meta.json": json.dumps(OTHER)},
     "holds a sweep with a different settings", None),
    ({"sweep.jsonl": _line(_row("a")), "sweep_meta.json": "{"}, "sweep_meta.json: not valid JSON",
     None),
    ({"sweep.jsonl": _line(_row("a")) + '{"key": "to'}, None, ["a"]),  # torn: repaired
]


@pytest.mark.parametrize("files, words, keys", RESULTS_FILES,
                         ids=["ok", "other digest", "no digest", "other digest, with meta",
                              "garbage line", "not an object", "other meta", "bad meta", "torn"])
def test_results_file_of_unknown_settings_is_refused(tmp_path, monkeypatch, files, words, keys):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    replaced, real_replace = [], os.replace

    def spy(src, dst):
        replaced.append((os.path.dirname(src), os.path.basename(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    if words is not None:
        with pytest.raises(InputError) as err:
            sw.open_results(str(tmp_path), META)
        assert words in str(err.value) and "fresh" in str(err.value)
        for name, text in files.items():  # nothing changed
            assert (tmp_path / name).read_text() == text
        assert sorted(os.listdir(tmp_path)) == sorted(files)
        return
    done = sw.open_results(str(tmp_path), META)
    assert list(done) == keys
    assert json.loads((tmp_path / "sweep_meta.json").read_text()) == META
    lines = (tmp_path / "sweep.jsonl").read_text().splitlines()
    assert [json.loads(x)["key"] for x in lines] == keys  # a torn last line is dropped
    torn = "to" in files["sweep.jsonl"]
    assert (str(tmp_path), "sweep.jsonl") in replaced if torn else True
    assert all(d == str(tmp_path) for d, _ in replaced)  # temporary files in the same folder
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_fresh_discards_a_results_file_of_other_settings(tmp_path):
    (tmp_path / "sweep.jsonl").write_text(_line(_row("a", "b" * 12)))
    assert sw.open_results(str(tmp_path), META, fresh=True) == {}
    assert not (tmp_path / "sweep.jsonl").exists()


@pytest.mark.integration
def test_second_sweep_on_the_same_folder_is_refused(tmp_path):
    out = str(tmp_path)
    code = ("import sys\nfrom sweeps.sweep import sweep_lock\n"
            "try:\n    with sweep_lock(sys.argv[1]):\n        print('locked')\n"
            "except ValueError as e:\n    print('refused:', e)\n")
    env = dict(os.environ, PYTHONPATH=ROOT)
    with sw.sweep_lock(out):
        with pytest.raises(InputError, match=re.escape(f"another sweep is writing {out} "
                                                       f"(process {os.getpid()} holds")):
            with sw.sweep_lock(out):
                pass
        p = subprocess.run([sys.executable, "-c", code, out], env=env, cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert p.stdout.startswith("refused: another sweep is writing"), p.stderr[-2000:]
    with sw.sweep_lock(out):  # released: the next sweep may run
        pass


# ----------------------------------------------------------------------------- grid command line

#: (arguments, words of argparse's error)
BAD_ARGS = [
    (["--w-gen", ","], "expected at least one number, got ','"),
    (["--w-gen", ""], "expected at least one number"),
    (["--init-alpha", " , "], "expected at least one number"),
    (["--kappa", ","], "expected at least one number"),
    (["--init-D", ","], "expected at least one init_D value"),
    (["--w-gen", "0.1,x"], "expected comma-separated numbers"),
    (["--controllers", ","], "expected comma-separated prior kinds"),
    (["--controllers", "full,fulll"], "expected comma-separated prior kinds"),
    (["--random", "0"], "expected a whole number >= 1"),
    (["--chunk", "-2"], "expected a whole number >= 1"),
    (["--cpu-devices", "0"], "expected a whole number >= 1"),
    (["--diverge-at", "nan"], "expected a finite number > 0"),
    (["--process-id", "0"], "need --distributed"),
    (["--distributed", "--coordinator", "127.0.0.1:1"], "give all of --coordinator"),
    (["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
     "--process-id must lie in [0, 2)"),
]


@pytest.mark.parametrize("argv, words", BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_grid_refuses_bad_arguments(capsys, argv, words):
    with pytest.raises(SystemExit) as ex:
        grid.parse_args(argv)
    assert ex.value.code == 2 and words in capsys.readouterr().err
    assert len(grid.configurations(grid.parse_args([]))) == 27  # the default grid is unchanged
    assert len(grid.configurations(grid.parse_args(["--w-gen", "0.1"]))) == 9


def test_grid_distributed_arguments_fall_back_to_the_environment(monkeypatch):
    monkeypatch.setenv("JLWPR_COORDINATOR", "10.0.0.1:1234")
    monkeypatch.setenv("JLWPR_NUM_PROCESSES", "4")
    monkeypatch.setenv("JLWPR_PROCESS_ID", "3")
    a = grid.parse_args(["--distributed"])
    assert (a.coordinator, a.num_processes, a.process_id) == ("10.0.0.1:1234", 4, 3)
    assert grid.parse_args(["--distributed", "--process-id", "1"]).process_id == 1


# ----------------------------------------------------------------------------- both command lines


def _main(command, *argv):
    """``sweeps.paper`` or ``sweeps.grid``'s `main` on the smoke protocol, quietly."""
    if command == "paper":
        return paper.main(["--protocol", "smoke", "--no-progress", *argv])
    return grid.main(["--task", "stream", "--protocol", "smoke", "--cpu-devices", "1",
                      "--no-progress", *argv])


#: ways ``--out`` cannot be written: a path that is a file, a folder under a file, a read-only
#: folder (root writes there anyway: skipped)
BAD_OUT = ["a file", "under a file", "read-only"]


@pytest.mark.parametrize("case", BAD_OUT)
@pytest.mark.parametrize("command", ["paper", "grid"])
def test_commands_refuse_an_output_folder_they_cannot_write(tmp_path, capsys, no_work, command,
                                                            case):
    (tmp_path / "file").write_text("x")
    out = {"a file": tmp_path / "file", "under a file": tmp_path / "file" / "res",
           "read-only": tmp_path / "ro"}[case]
    if case == "read-only":
        out.mkdir()
        out.chmod(0o555)
        if os.access(out, os.W_OK):
            pytest.skip("this user writes into read-only folders (root)")
    rc = _main(command, "--out", str(out))
    err = capsys.readouterr().err
    assert rc == 2 and f"python -m sweeps.{command}: error: cannot write the results folder " \
                       f"{out}" in err, err
    assert (tmp_path / "file").read_text() == "x"
    assert case != "read-only" or list(out.iterdir()) == []


@pytest.mark.parametrize("command", ["paper", "grid"])
def test_commands_refuse_a_settings_file_that_is_not_utf8(tmp_path, capsys, no_work, command):
    path = tmp_path / "settings.json"
    path.write_bytes(b"\xff\xfe{")
    rc = _main(command, "--config", str(path), "--out", str(tmp_path / "out"))
    err = capsys.readouterr().err
    assert rc == 2 and f"python -m sweeps.{command}: error: {path} is not UTF-8 text" in err, err
    assert not (tmp_path / "out").exists()


#: (grid arguments, words of the error: the option, its value and the range's validator's)
GRID_RANGES = [
    (["--w-gen", "1.5"], "--w-gen 1.5: lwpr: w_gen must lie in (0.0, 1.0), got 1.5"),
    (["--w-gen", "0.1,nan"], "--w-gen nan: lwpr: w_gen must be finite, got nan"),
    (["--init-D", "0"], "--init-D 0: lwpr: init_D must be finite and > 0"),
    (["--init-D", "2:0:1"], "--init-D 2:0:1: lwpr: init_D must be finite and > 0"),
    (["--init-alpha", "0"], "--init-alpha 0: lwpr: init_alpha must be finite and > 0, got 0.0"),
    (["--penalty", "-1"], "--penalty -1: lwpr: penalty must lie in [0.0, inf), got -1.0"),
    (["--kappa", "-1"], "--kappa -1: kappa must be finite and > 0, got -1.0"),
]


@pytest.mark.parametrize("argv, words", GRID_RANGES, ids=[" ".join(a) for a, _ in GRID_RANGES])
def test_grid_refuses_values_out_of_range_naming_the_option(tmp_path, capsys, no_work, argv,
                                                            words):
    out = tmp_path / "out"
    rc = _main("grid", *argv, "--out", str(out))
    err = capsys.readouterr().err
    assert rc == 2 and f"python -m sweeps.grid: error: {words}" in err, err
    assert not out.exists()  # refused before the folder is touched
    with pytest.raises(AssertionError, match="work started"):  # values in range: accepted
        _main("grid", "--w-gen", "0.5", "--init-D", "2:50:0.5", "--penalty", "0",
              "--kappa", "2", "--out", str(out))


# ----------------------------------------------------------------------------- two processes

SMALL = {"capacity": 16, "active_size": 4}
GRID_ARGS = ["--task", "stream", "--protocol", "smoke", "--stage", "slow", "--plant", "native",
             "--w-gen", "0.05,0.15,0.2,0.25,0.3,0.35,0.4,0.45", "--init-alpha", "10",
             "--init-D", "2:50:0.5", "--cpu-devices", "1", "--no-figures", "--no-progress"]
N_CONFIGS = 9  # eight and the default


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _grid(args, **kw) -> subprocess.Popen:
    """``python -m sweeps.grid`` in a fresh interpreter (tests/subprocess_run.py's env)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, "-m", "sweeps.grid", *GRID_ARGS, *args], env=env,
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kw)


def _pair(out, config):
    port = _free_port()
    return [_grid(["--config", config, "--out", out, "--distributed", "--coordinator",
                   f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)])
            for i in (0, 1)]


def _finish(procs, timeout=900):
    outs = [p.communicate(timeout=timeout) for p in procs]
    for p, (_, e) in zip(procs, outs, strict=True):
        assert p.returncode == 0, e[-3000:]
    return [o for o, _ in outs]


def _rows(out):
    return {r["key"]: r for r in sw.read_rows(os.path.join(out, "sweep.jsonl"))}


def _same_rows(a, b):
    """The same configurations, statuses and counts; errors equal to round-off (the programs of
    one and of two processes are compiled apart)."""
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].keys() == b[k].keys(), k
        for f, v in a[k].items():
            if isinstance(v, float) or (isinstance(v, list) and v and isinstance(v[0], float)):
                np.testing.assert_allclose(b[k][f], v, rtol=1e-12, err_msg=f"{k} {f}")
            else:
                assert b[k][f] == v, (k, f)


@pytest.mark.integration
def test_two_processes_give_the_rows_of_one_written_once_and_resume(tmp_path):
    config = _write(tmp_path, SMALL)
    one = str(tmp_path / "one")
    (stdout,) = _finish([_grid(["--config", config, "--out", one, "--chunk", "1"])])
    assert f"{N_CONFIGS} configurations ({N_CONFIGS} computed now" in stdout
    ref = _rows(one)

    two = str(tmp_path / "two")
    p0, p1 = _finish(_pair(two, config))
    assert f"{N_CONFIGS} configurations ({N_CONFIGS} computed now" in p0
    assert "process 0 writes the results" in p1
    lines = open(os.path.join(two, "sweep.jsonl")).read().splitlines()
    assert len(lines) == N_CONFIGS  # written once
    _same_rows(ref, _rows(two))
    summary = json.load(open(os.path.join(two, "sweep.json")))
    assert summary["processes"] == 2 and len(summary["devices"]) == 2

    killed = str(tmp_path / "killed")
    procs = _pair(killed, config)
    rows_path = os.path.join(killed, "sweep.jsonl")
    t0 = time.time()
    while not (os.path.exists(rows_path) and open(rows_path).read().endswith("\n")):
        assert time.time() - t0 < 600 and procs[0].poll() is None, "no row was written"
        time.sleep(0.02)
    procs[1].send_signal(signal.SIGKILL)
    time.sleep(2)
    procs[0].send_signal(signal.SIGKILL)  # it waits for the dead process
    for p in procs:
        p.communicate()
    k = len(sw.read_rows(rows_path))
    assert 1 <= k < N_CONFIGS
    p0, _ = _finish(_pair(killed, config))
    assert (f"{N_CONFIGS} configurations ({N_CONFIGS - k} computed now, {k} from the results "
            "file)") in p0
    assert len(open(rows_path).read().splitlines()) == N_CONFIGS
    _same_rows(ref, _rows(killed))
