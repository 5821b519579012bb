"""The friction reading (issue 14): `dynamics.with_friction`, `Settings.friction`, the plant,
the priors and CT following one reading, and the paper's shape (`sweeps.report.shape`)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
from sweeps import control, paper, report
from sweeps import protocol as proto
from sweeps import trajectory as tr
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.settings import FRICTION_READINGS, OMEGA_DEFAULTS, InputError, Settings
from tests.subprocess_run import ROOT
from tests.sweeps import FORMER_LWPR

READINGS = ("rtb", "eq9", "none")

# ----------------------------------------------------------------------------- with_friction


def test_readings_are_the_same_everywhere():
    assert FRICTION_READINGS == dynamics.FRICTION_READINGS == READINGS
    assert set(OMEGA_DEFAULTS) == set(READINGS)
    for argv in (["--friction", "eq9"], ["--friction", "none"]):
        assert paper.parse_args(argv).friction == argv[1]
    with pytest.raises(SystemExit):
        paper.parse_args(["--friction", "eq10"])


def test_with_friction_against_the_constants():
    robot = dynamics.puma560()
    B = np.array([1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6])
    Tc = np.array([(0.395, -0.435), (0.126, -0.071), (0.132, -0.105), (11.2e-3, -16.9e-3),
                   (9.26e-3, -14.5e-3), (3.96e-3, -10.5e-3)])
    G = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
    # rtb: today's robot, joint side G^2 B and |G| Tc (docs/robot.md §1)
    assert dynamics.with_friction(robot, "rtb") is robot
    vf, cp, cn = (np.asarray(a) for a in dynamics.friction_coefficients(robot))
    np.testing.assert_allclose(vf, G**2 * B, rtol=1e-15)
    np.testing.assert_allclose(vf, [5.802, 9.497, 3.980, 0.4116, 0.4273, 0.2158], rtol=1e-3)
    np.testing.assert_allclose(cp, [24.73, 13.58, 7.089, 0.8516, 0.6660, 0.3037], rtol=1e-3)
    # eq9: RTB's B and Tc as they stand, at the joint
    eq9 = dynamics.with_friction(robot, "eq9")
    vf, cp, cn = (np.asarray(a) for a in dynamics.friction_coefficients(eq9))
    np.testing.assert_allclose(vf, B, rtol=1e-14)
    np.testing.assert_allclose(cp, Tc[:, 0], rtol=1e-14)
    np.testing.assert_allclose(cn, Tc[:, 1], rtol=1e-14)
    qd = jnp.array([1.0, -2.0, 0.5, -0.1, 0.0, 3.0])
    s = np.sign(np.asarray(qd))
    want = B * np.asarray(qd) + np.where(s > 0, Tc[:, 0], np.where(s < 0, Tc[:, 1], 0.0))
    np.testing.assert_allclose(dynamics.friction(eq9, qd), want, rtol=1e-13, atol=1e-18)
    # none: no friction at all
    none = dynamics.with_friction(robot, "none")
    assert not np.any(np.asarray(dynamics.friction(none, qd)))
    # kinematics, inertials and the armature are untouched
    for r in (eq9, none):
        for f in ("a", "d", "alpha", "m", "r", "I", "Jm", "G", "qlim", "gravity"):
            np.testing.assert_array_equal(getattr(r, f), getattr(robot, f))
    # the controller's model: +10 % on the joint-side friction in every reading
    for r in (robot, eq9):
        want = [1.1 * np.asarray(c) for c in dynamics.friction_coefficients(r)]
        got = dynamics.friction_coefficients(dynamics.perturb(r, scale=1.1))
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-14)


@pytest.mark.parametrize("bad", ["eq10", "RTB", None, 9])
def test_with_friction_refuses_an_unknown_reading(bad):
    with pytest.raises(ValueError, match="friction reading must be one of"):
        dynamics.with_friction(dynamics.puma560(), bad)


# ----------------------------------------------------------------------------- settings


def test_settings_friction_validation_and_defaults(tmp_path):
    assert Settings().friction == "rtb" and Settings().omega == OMEGA_DEFAULTS["rtb"] == 5.0
    for r in READINGS:
        s = Settings(friction=r)
        assert s.omega == OMEGA_DEFAULTS[r]
        assert Settings.from_dict(s.to_dict()) == s
        assert Settings(friction=r, omega=7.0).omega == 7.0  # an explicit omega is kept
    for bad in ("eq10", "", None, 1, ["rtb"]):
        with pytest.raises(InputError, match="friction must be one of"):
            Settings.from_dict({"friction": bad})
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"friction": "eq10"}))
    with pytest.raises(InputError, match=f"{path}: friction must be one of"):
        Settings.from_json(str(path))
    # the command line's --friction overrides the file, and omega follows unless the file sets it
    path.write_text(json.dumps({"friction": "rtb", "kappa": 2.0}))
    s = Settings.from_json(str(path), {"friction": "eq9"})
    assert (s.friction, s.kappa, s.omega) == ("eq9", 2.0, OMEGA_DEFAULTS["eq9"])
    path.write_text(json.dumps({"omega": 6.5}))
    assert Settings.from_json(str(path), {"friction": "none"}).omega == 6.5
    assert Settings.from_json(None, {"friction": "none"}) == Settings(friction="none")


def test_cli_refuses_a_bad_friction_in_the_settings_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"friction": "literal"}))
    args = paper.parse_args(["--config", str(path), "--out", str(tmp_path / "res")])
    with pytest.raises(InputError, match="friction must be one of"):
        paper.prepare(args)
    args = paper.parse_args(["--config", str(path), "--friction", "eq9",
                             "--out", str(tmp_path / "res")])
    assert paper.prepare(args).friction == "eq9"  # the flag overrides the file


# ----------------------------------------------------------------------------- plant, prior, CT


@pytest.fixture(scope="module")
def slow():
    traj, _ = tr.joint_trajectory(dynamics.puma560(), tr.SPEEDS["slow"], 1.0 / 400.0)
    return traj


N_STEPS = 540  # one ray, out and back (as tests/sweeps/test_control.py)


def _ct(robot, model, traj, plant):
    """CT with ``model`` on the plant of ``robot``; returns (rms, log, run) where ``run(model)``
    reruns the compiled loop with another model."""
    ref = Reference(traj.q[:N_STEPS], traj.qd[:N_STEPS], traj.qdd[:N_STEPS])
    loop = make_closed_loop(robot, LoopConfig(controller="ct", plant=plant))
    params = LoopParams(control.default_gains(model, traj.q[0]))

    def run(m):
        _, log = loop.run(m, params, loop.init(traj.q[0], jnp.zeros(6)), ref)
        return proto.rms_deg(log.q, ref.q), log

    return (*run(model), run)


@pytest.mark.parametrize("reading", READINGS)
def test_ct_exact_model_follows_the_reading(slow, reading):
    """The plant and the prior carry the same friction: every learning sample (q, qd, qdd_obs)
    -> u is exact inverse dynamics of the reading's full prior, and CT with the exact model
    tracks. On the native plant with the rtb reading the Coulomb step (25 N m on joint 1) under
    the 2.5 ms zero-order hold is not compensated between samples (measured 0.90 deg average
    against 0.01 deg for eq9 and none), so rtb runs on brax (its Euler step applies the friction
    of the start of each 0.5 ms substep; measured 0.072 deg average, 0.18 deg on joint 5), with a
    bound of 0.25 deg; a model of another reading on the same plant is far off."""
    robot = dynamics.with_friction(dynamics.puma560(), reading)
    plant = "brax" if reading == "rtb" else "native"
    rms, log, run = _ct(robot, robot, slow, plant)
    full = dynamics.make_prior(robot, "full")
    tau = jax.vmap(full)(jnp.concatenate([log.q, log.qd, log.qdd], axis=1))
    np.testing.assert_allclose(tau, log.u, rtol=0, atol=1e-6)  # brax: Newton-Schulz M^-1
    assert rms.max() < (0.25 if reading == "rtb" else 0.05), rms
    assert rms.mean() < (0.1 if reading == "rtb" else 0.015), rms
    other = {"rtb": "none", "eq9": "rtb", "none": "rtb"}[reading]
    wrong, _ = run(dynamics.with_friction(dynamics.puma560(), other))
    assert wrong.mean() > 5 * rms.mean() + 0.1, (wrong, rms)


def test_experiment_builds_everything_from_the_reading():
    from dynamics.mjcf import mj_model
    from sweeps.experiment import experiment

    exp = experiment(Settings(friction="eq9", model_scale=1.0))
    robot = dynamics.with_friction(dynamics.puma560(), "eq9")
    for f in robot._fields:
        np.testing.assert_array_equal(getattr(exp.robot, f), getattr(robot, f))
        np.testing.assert_array_equal(getattr(exp.model, f), getattr(robot, f))
    B = [1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6]  # RTB's, as they stand
    np.testing.assert_allclose(dynamics.friction_coefficients(exp.robot)[0], B, rtol=1e-14)
    # the brax plant's joint damping is the reading's viscous constant
    np.testing.assert_allclose(mj_model(exp.robot, 5e-4).dof_damping, B, rtol=1e-14)
    assert exp.settings.omega == OMEGA_DEFAULTS["eq9"]


# ----------------------------------------------------------------------------- the shape


def _tables(values: dict) -> dict:
    """Tables of `report.table_rows` from {table: {controller: {(traj, stage): avg}}} under the
    quick protocols (every joint equal to the average)."""
    out = {}
    for p in proto.PROTOCOLS["quick"]:
        s, f = p.eval_cycles()
        res = {}
        for ctrl, v in values[p.name].items():
            if ctrl == "ct":
                res[ctrl] = {t: np.full((1, 6), v[t]) for t in ("slow", "fast")}
                continue
            res[ctrl] = {}
            for traj, n in (("slow", s), ("fast", f)):
                c = np.full((n + 1, 6), v[(traj, "initial")])
                c[n] = v[(traj, "trained")]
                res[ctrl][traj] = c
        out[p.name] = report.table_rows(p.name, res, p)
    return out


def _paper_values() -> dict:
    """The paper's averages; the learner a table does not report gets plausible values."""

    def learner(table):
        k = list(report.PAPER[table])
        avg = [report._paper_avg(table, name) for name in k[:4]]
        return {("slow", "initial"): avg[0], ("slow", "trained"): avg[1],
                ("fast", "initial"): avg[2], ("fast", "trained"): avg[3]}

    ct = {"slow": 0.98, "fast": 0.9}
    full, grav = learner("table1"), learner("table2")
    grav90 = {("slow", "initial"): grav[("slow", "initial")], ("slow", "trained"): 0.8,
              ("fast", "initial"): 2.9, ("fast", "trained"): 0.9}
    full150 = {("slow", "initial"): full[("slow", "initial")], ("slow", "trained"): 0.58,
               ("fast", "initial"): 0.75, ("fast", "trained"): 0.66}
    return {"table1": {"lwpr-full": full, "lwpr-gravity": grav90, "ct": ct},
            "table2": {"lwpr-gravity": grav, "lwpr-full": full150, "ct": ct}}


CLAIMS = ("full_learns_slow", "full_learns_fast", "gravity_learns_slow", "gravity_learns_fast",
          "gravity_starts_worse_slow", "gravity_starts_worse_fast", "gravity_needs_longer",
          "full_beats_ct_slow", "full_fast_close_to_slow", "gravity_much_worse_fast",
          "gravity_beats_ct_slow", "full_starts_worse_than_ct")


def test_shape_holds_on_the_papers_own_tables():
    sh = report.shape(_tables(_paper_values()))
    assert tuple(sh) == CLAIMS
    assert all(c["holds"] is True for c in sh.values()), {k: c for k, c in sh.items()
                                                          if not c["holds"]}
    assert sh["full_beats_ct_slow"]["paper"]["ratio"] == pytest.approx(0.60 / 0.98, abs=1e-3)
    assert sh["full_beats_ct_slow"]["ours"]["ratio"] == pytest.approx(0.60 / 0.98, abs=1e-3)
    assert sh["gravity_learns_slow"]["paper"]["trained"] == pytest.approx(0.6033, abs=1e-4)
    json.dumps(sh, allow_nan=False)
    assert sh["gravity_beats_ct_slow"]["paper"]["ratio_printed"] == pytest.approx(0.91 / 0.98)
    assert sh["full_starts_worse_than_ct"]["paper"]["ratio"] == pytest.approx(1.24 / 0.98)
    lines = report.shape_lines(sh)
    assert len(lines) == len(CLAIMS) and all(x.startswith("holds") for x in lines)
    assert report.shape_counts(sh) == {"holds": 12, "fails": 0, "better": 0, "n/a": 0}
    assert report.shape_count_line(sh).startswith("12 claims: 12 hold, 0 fail, 0 better")


def test_shape_ct_claims_hold_on_the_printed_row_fail_or_are_better():
    """The gravity prior after Table 2's slow training "clearly outperforms" CT (the paper's
    printed 0.91 vs 0.98 is clear enough); the full prior's first slow cycle is above CT's
    (1.24 vs 0.98): a full prior better than CT there fails as BETTER, not FAILS."""
    v = _paper_values()
    v["table2"]["lwpr-gravity"][("slow", "trained")] = 0.91  # as printed
    assert report.shape(_tables(v))["gravity_beats_ct_slow"]["holds"] is True
    v["table2"]["lwpr-gravity"][("slow", "trained")] = 0.97  # below CT, not clearly
    v["table1"]["lwpr-full"][("slow", "initial")] = 0.95  # better than CT from the start
    sh = report.shape(_tables(v))
    verdicts = {k: c["verdict"] for k, c in sh.items() if c["verdict"] != "holds"}
    assert verdicts == {"gravity_beats_ct_slow": "fails", "full_starts_worse_than_ct": "better"}
    assert sh["full_starts_worse_than_ct"]["holds"] is False
    lines = dict(zip(sh, report.shape_lines(sh), strict=True))
    assert lines["gravity_beats_ct_slow"].startswith("FAILS ")
    assert lines["full_starts_worse_than_ct"].startswith("BETTER")
    assert "FAILS" not in lines["full_starts_worse_than_ct"]
    assert report.shape_counts(sh) == {"holds": 10, "fails": 1, "better": 1, "n/a": 0}
    assert report.shape_count_line(sh).startswith("12 claims: 10 hold, 1 fail, 1 better")
    v["table1"]["lwpr-full"][("slow", "initial")] = 1.5  # worse than CT: holds again
    v["table2"]["ct"] = {"slow": 1.2, "fast": 0.9}  # Table 2's CT: 0.97 / 1.2 is clear
    sh = report.shape(_tables(v))
    assert sh["full_starts_worse_than_ct"]["verdict"] == "holds"
    assert sh["gravity_beats_ct_slow"]["verdict"] == "holds"


def test_shape_fast_far_from_a_better_slow_level_is_better_not_failed():
    """After fast training the full prior is "close to its slow level" (ratio <= 1.5): a fast
    level at the paper's (0.68) or below, far above a slow level much better than the paper's
    (0.60), fails as BETTER (the desired reading's 0.62 against 0.14); a fast level worse than
    the paper's FAILS."""
    v = _paper_values()
    v["table1"]["lwpr-full"][("slow", "trained")] = 0.14
    v["table1"]["lwpr-full"][("fast", "trained")] = 0.62
    c = report.shape(_tables(v))["full_fast_close_to_slow"]
    assert c["verdict"] == "better" and c["ours"]["ratio"] == pytest.approx(0.62 / 0.14)
    v["table1"]["lwpr-full"][("fast", "trained")] = 0.70
    assert report.shape(_tables(v))["full_fast_close_to_slow"]["verdict"] == "fails"


def test_shape_fails_where_our_numbers_disagree():
    v = _paper_values()
    v["table1"]["lwpr-full"][("fast", "trained")] = 7.0  # fast does not learn, far from slow
    v["table1"]["lwpr-full"][("slow", "trained")] = 1.1  # worse than CT (0.98)
    v["table2"]["lwpr-gravity"][("fast", "initial")] = 0.9  # transfers as well as full
    v["table1"]["lwpr-gravity"][("slow", "trained")] = 1.0  # reaches full's level as fast
    sh = report.shape(_tables(v))
    failed = {k for k, c in sh.items() if not c["holds"]}
    assert failed == {"full_learns_fast", "full_beats_ct_slow", "full_fast_close_to_slow",
                      "gravity_much_worse_fast", "gravity_needs_longer"}
    assert {c["verdict"] for k, c in sh.items() if k in failed} == {"fails"}
    assert sh["full_beats_ct_slow"]["ours"]["ratio"] == pytest.approx(1.1 / 0.98)
    assert "FAILS" in "\n".join(report.shape_lines(sh))


def test_shape_leaves_out_claims_of_controllers_not_run_and_flags_non_finite():
    v = _paper_values()
    only_full = {t: {k: x for k, x in d.items() if k != "lwpr-gravity"} for t, d in v.items()}
    sh = report.shape(_tables(only_full))
    assert set(sh) == {"full_learns_slow", "full_learns_fast", "full_beats_ct_slow",
                       "full_fast_close_to_slow", "full_starts_worse_than_ct"}
    no_ct = {t: {k: x for k, x in d.items() if k != "ct"} for t, d in only_full.items()}
    assert "full_beats_ct_slow" not in report.shape(_tables(no_ct))
    v["table1"]["lwpr-full"][("fast", "trained")] = float("nan")  # a diverged learner
    sh = report.shape(_tables(v))
    assert sh["full_learns_fast"]["holds"] is None and sh["full_learns_slow"]["holds"] is True
    assert sh["full_learns_fast"]["verdict"] == "n/a" and report.shape_counts(sh)["n/a"] == 2
    assert report.shape({}) == {}


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
@pytest.mark.integration
def test_smoke_protocol_shape_with_eq9(tmp_path):
    """The smoke protocol under the eq9 reading writes the shape to summary.json and prints it;
    the claims that hold at this length hold (for the learner they were measured with, the
    former init_D and w_gen; `SMOKE_HOLDS`)."""
    out, base = tmp_path / "res", tmp_path / "former.json"
    base.write_text(json.dumps({"lwpr": FORMER_LWPR}))
    p = subprocess.run(
        [sys.executable, "-m", "sweeps.paper", "--protocol", "smoke", "--friction", "eq9",
         "--controllers", "full,gravity", "--no-figures", "--no-progress", "--out", str(out),
         "--config", str(base)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT), capture_output=True, text=True,
        timeout=3000,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["friction"] == "eq9" and s["settings"]["omega"] == OMEGA_DEFAULTS["eq9"]
    assert set(s["shape"]) == set(CLAIMS)
    assert "Shape of the paper" in p.stdout and "friction eq9" in p.stdout
    for claim in SMOKE_HOLDS:
        assert s["shape"][claim]["holds"] is True, (claim, s["shape"][claim])


#: The claims that hold on the smoke protocol (1 slow + 1 fast training cycle) under eq9, with a
#: margin (measured with the former 400-slot defaults, deg: full 0.525 -> 0.279, gravity 0.987 -> 0.465,
#: CT 0.995; the quick-protocol search with room: full 0.27 -> 0.09 with the default). On fast the
#: learners are at 6-11 deg (full_learns_fast held by 0.17 deg: not asserted).
SMOKE_HOLDS = ("full_learns_slow", "gravity_learns_slow", "gravity_starts_worse_slow",
               "gravity_needs_longer", "full_beats_ct_slow")
