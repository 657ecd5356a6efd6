"""Carver et al.'s two-step deadbeat control on the 3D SLIP."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from slip_core.control.deadbeat3d import Deadbeat3D, apply_first_step_policy, rank_analysis
from slip_core.physics.maps import energy


@pytest.fixture(scope="module")
def db():
    return Deadbeat3D()


def lateral(db, dy=0.02, dvy=0.05):
    x = db.x_star.copy()
    x[2] += dy
    x[3] += dvy
    return x


def test_rank_argument_of_appendix_b(db):
    r = rank_analysis(db)
    assert r["rank_dr1_du"] == 4 and not r["one_step_trajectory_possible"]  # 5 targets, rank 4
    assert not r["one_step_path_possible"]  # even without x: rank 3 < 4
    assert r["block_sagittal_rows_mediolateral_cols_max"] < 1e-9  # block diagonal by symmetry
    assert r["block_mediolateral_rows_sagittal_cols_max"] < 1e-9
    assert r["rank_J_mm_one_step"] == 1 and r["rank_J_mm_two_step"] == 2
    assert r["rank_dr2_du"] == 5 and r["two_step_trajectory_possible"]


@pytest.mark.parametrize("synergy", ["E1", "E2", "G"])
def test_two_step_correction_to_1e6(db, synergy):
    s = db.solve(lateral(db), synergy)
    assert s.ok, s.reason
    assert s.apex_error[1] <= 1e-6  # its time is slip bench --only deadbeat3d's, never a test's


@pytest.mark.parametrize("synergy", ["E1", "G"])
def test_iterated_first_step_policy_is_two_step_deadbeat(db, synergy):
    xs = apply_first_step_policy(db, lateral(db), 3, synergy)
    assert xs is not None
    assert np.linalg.norm(xs[2] - db.reference(2)) <= 1e-6
    assert np.linalg.norm(xs[3] - db.reference(3)) <= 1e-6


def test_g_corrects_sagittal_perturbations_in_one_step(db):
    for k, d in ((1, 0.2), (4, 0.01), (0, 0.1)):
        x = db.x_star.copy()
        x[k] += d
        s = db.solve(x, "G")
        assert s.ok and s.apex_error[0] <= 1e-6
        np.testing.assert_allclose(s.controls[1], db.u_star, rtol=1e-9, atol=1e-9)  # second step = reference


def test_e2_never_corrects_energy_when_iterated(db):
    x = db.x_star.copy()
    x[4] += 0.01
    e0 = energy(db.x_star, db.params)
    xs = apply_first_step_policy(db, x, 4, "E2")
    de = [energy(s, db.params) - e0 for s in xs]
    assert all(abs(d - de[0]) < 1e-6 * e0 for d in de) and de[0] > 1.0
    e1 = apply_first_step_policy(db, x, 1, "E1")
    assert abs(energy(e1[1], db.params) - e0) < 1e-6 * e0  # E1 corrects it in one step


def test_compass_correction_needs_one_step(db):
    s = db.solve(lateral(db), "E1", "compass")
    assert s.ok and len(s.controls) == 1
    np.testing.assert_allclose(s.apexes[0][[1, 3, 4]], db.x_star[[1, 3, 4]], atol=1e-9)


def test_outside_the_domain_is_a_clear_failure(db):
    x = db.x_star.copy()
    x[3] += 3.0  # a huge lateral push
    s = db.solve(x, "E1")
    assert not s.ok and s.reason


def test_cli_deadbeat_json():
    r = subprocess.run([sys.executable, "-m", "slip_core", "deadbeat", "--model", "3d", "--synergy", "E1",
                        "--criteria", "trajectory", "--perturb", "vy=0.05", "--perturb", "y=0.02", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["ok"] and len(d["steps"]) == 2 and d["apex_error"][1] <= 1e-6
    assert {"touchdown_angle", "azimuth", "stiffness_compression", "stiffness_decompression"} <= set(d["steps"][0])


def test_cli_deadbeat_bad_perturbation_is_one_line():
    r = subprocess.run([sys.executable, "-m", "slip_core", "deadbeat", "--perturb", "w=1"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1


def test_runtime_law_is_exact_after_polish(models_dir):
    from slip_core.artifacts.laws import LAW_BOX
    from slip_core.control.deadbeat3d import DeadbeatController3D
    from slip_core.physics.maps import step

    ctl = DeadbeatController3D.from_dir(models_dir)
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = ctl.db.x_star.copy()
        x[[1, 2, 3, 4]] += rng.uniform(LAW_BOX[:, 0] * 0.6, LAW_BOX[:, 1] * 0.6)
        ctl.reset()
        for _ in range(2):
            c = ctl.solve(x, math.inf)  # its speed: slip bench --only deadbeat3d
            assert not c.fallback
            x = step(x, c.control(), ctl.db.params).apex
        assert np.linalg.norm((x - ctl.db.x_star)[1:]) <= 1e-6
    law_only = ctl.law(ctl.db.x_star)
    assert law_only is not None and abs(law_only[0] - ctl.db.u_star[0]) < 1e-2  # the cubic alone: ~5 mrad


def test_broydens_update_of_the_held_jacobian_reaches_the_same_schedule_in_fewer_rollouts(models_dir, monkeypatch):
    """The secant update costs no rollout and makes each chord step contract faster: the same roots (exact
    two-step deadbeat, the same controls), with fewer residual and Jacobian evaluations in all."""
    from slip_core.artifacts.laws import LAW_BOX
    from slip_core.control.deadbeat3d import DeadbeatController3D, DeadbeatProblem

    rollouts = []
    residual, residual_jac = DeadbeatProblem.residual, DeadbeatProblem.residual_jac
    monkeypatch.setattr(DeadbeatProblem, "residual", lambda pb, x, v: rollouts.append(1) or residual(pb, x, v))
    monkeypatch.setattr(DeadbeatProblem, "residual_jac",  # n + 1 schedules (forward differences)
                        lambda pb, x, v, forward=False: rollouts.append(5) or residual_jac(pb, x, v, forward))
    ctl = DeadbeatController3D.from_dir(models_dir)
    rng = np.random.default_rng(5)
    used = {True: 0, False: 0}
    for _ in range(12):
        x = ctl.db.x_star.copy()
        x[[1, 2, 3, 4]] += rng.uniform(LAW_BOX[:, 0] * 0.3, LAW_BOX[:, 1] * 0.3)
        answers = {}
        for secant in (True, False):
            ctl.db = Deadbeat3D(secant_updates=secant)
            ctl.reset()
            rollouts.clear()
            answers[secant] = np.array(ctl.solve(x, math.inf).control())
            used[secant] += sum(rollouts)
            assert ctl.last_path == "law" and ctl._plan is not None, secant  # polished to an exact schedule
        # both are the root of the same square system to Newton's 1e-10: equal far inside 1e-6 (rad, k/k*)
        assert np.max(np.abs((answers[True] - answers[False]) / ctl.db.scale)) < 1e-6
    assert used[True] < used[False]


def test_the_polish_starts_no_jacobian_that_would_end_past_its_budget():
    """On a fake clock: a 3 s Jacobian, a 1 s residual, a 4.5 s budget. The polish takes one Jacobian and one
    chord step (at 4 s), and stops before a second Jacobian would end at 7 s."""
    t = [0.0]

    class SlowProblem:  # r(v) = v - 1 seen through a Jacobian 4x too large: each chord step only shrinks it to 3/4
        def residual(self, x, v):
            t[0] += 1.0
            return v - 1.0

        def residual_jac(self, x, v, forward=False):
            t[0] += 3.0
            return v - 1.0, 4.0 * np.eye(1)

    db = Deadbeat3D()
    db.jacobian_cost.clock = db.residual_cost.clock = lambda: t[0]
    v, it, res, why = db.polish(SlowProblem(), np.zeros(5), np.zeros(1), 4.5, 0.0)
    assert v is None and why == "budget exhausted while polishing"
    assert t[0] == 4.0 and it == 2  # nothing started that would end past 4.5 s


def test_a_polish_that_stalls_stops_after_two_stalled_newton_steps():
    """r(v) = v^2 + 1 has no root: each Newton step from a fresh Jacobian leaves more than half the residual, so
    the polish stops at the second such step, long before its 8 Jacobians, and says why."""
    jacobians = []

    class Rootless:
        def residual(self, x, v):
            return v**2 + 1.0

        def residual_jac(self, x, v, forward=False):
            jacobians.append(1)
            return v**2 + 1.0, np.diag(2.0 * v)

    db = Deadbeat3D()
    v, it, res, why = db.polish(Rootless(), np.zeros(5), np.array([0.3]), math.inf, 0.0)
    assert v is None and why.startswith("warm-started Newton stalled")
    assert len(jacobians) <= db.stalls + 1 < db.polish_iterations


def test_the_polish_near_the_edge_of_the_solutions_stalls_early_and_the_law_answers(models_dir, monkeypatch):
    """Just inside the law's box at z* - 2.7 mm (a ros bench apex) there is no exact two-step law: the polish
    gives up after at most stalls + 2 Jacobians (it took all 8 before), and the law's own schedule answers."""
    from slip_core.control.deadbeat3d import DeadbeatController3D, DeadbeatProblem

    jacobians = []
    residual_jac = DeadbeatProblem.residual_jac
    monkeypatch.setattr(DeadbeatProblem, "residual_jac",
                        lambda pb, x, v, forward=False: jacobians.append(1) or residual_jac(pb, x, v, forward))
    ctl = DeadbeatController3D.from_dir(models_dir)
    x = ctl.db.x_star.copy()
    x[[1, 4]] += (-0.0066, -0.0027)
    c = ctl.solve(x, math.inf)
    assert ctl.last_path == "law" and ctl._plan is None  # answered by the law, unpolished
    assert np.allclose(c.control(), ctl.law(x), rtol=0, atol=1e-12)
    assert len(jacobians) <= ctl.db.stalls + 2


def test_predicted_apex_takes_the_plan_and_low_apexes_skip_the_continuation(models_dir):
    """An apex the last exact schedule predicted is answered by its next control, with no Newton; under a
    real-time budget an apex below the law's box (no two-step law there) never gets the 40-60 ms continuation, and
    under the node's 14 ms not the warm-started Newton either (it converged for none of the pushes measured)."""
    from slip_core.control.deadbeat3d import DeadbeatController3D
    from slip_core.control.factory import make_controller
    from slip_core.physics.maps import step
    from slip_core.physics.params import SPRINTER_3D

    class Recording(Deadbeat3D):
        def solve(self, x0, *a, **kw):
            self.calls.append(kw.get("guess") is not None)
            return super().solve(x0, *a, **kw)

    ctl = DeadbeatController3D.from_dir(models_dir, nlqr=make_controller("nlqr-nn-3d", models_dir, SPRINTER_3D,
                                                                         model="3d"))
    ctl.db = Recording()
    ctl.db.calls = []
    x = ctl.db.x_star.copy()
    x[[1, 3]] += (0.05, 0.1)  # in the box
    first = ctl.solve(x, math.inf)  # no deadline: a first, cold polish may take longer than a real-time budget
    assert not first.fallback and ctl.db.calls == [True]  # the law, polished
    plan = ctl._plan
    x = step(x, first.control(), ctl.db.params).apex
    second = ctl.solve(x, math.inf)
    assert ctl.db.calls == [True] and second.control() == tuple(float(v) for v in plan.control)  # no solve
    x = step(x, second.control(), ctl.db.params).apex
    assert np.linalg.norm((x - ctl.db.x_star)[1:]) < 1e-9
    third = ctl.solve(x, math.inf)
    assert ctl.db.calls == [True] and third.control() == tuple(float(v) for v in ctl.db.u_star)  # on the gait

    low = ctl.db.x_star.copy()
    low[4] -= 0.008  # 8 mm below the reference apex: below the box
    ctl.reset()
    ctl.db.calls = []
    c = ctl.solve(low, 0.0145)
    assert ctl.db.calls == [] and c.fallback and "NLQR" in c.reason  # the node's budget: all of it to the NLQR
    ctl.reset()
    ctl.db.calls = []
    c = ctl.solve(low, 0.05)
    assert ctl.db.calls == [True] and c.fallback  # from outside_min_budget: Newton warm-started at the box's edge
    ctl.reset()
    ctl.db.calls = []
    ctl.solve(low, math.inf)
    assert ctl.db.calls[0] is False  # with time to spare: the full continuation first


def test_3d_law_file_is_verified(models_dir, tmp_path):
    import shutil

    from slip_core.artifacts.laws import load_law_3d
    from slip_core.artifacts.manifest import ModelFileError

    d = tmp_path / "m"
    shutil.copytree(models_dir, d)
    raw = bytearray((d / "deadbeat-3d.npz").read_bytes())
    raw[-50] ^= 1
    (d / "deadbeat-3d.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFileError, match="sha256"):
        load_law_3d(str(d))


@pytest.mark.ros
def test_stack_recovers_a_lateral_push_in_two_steps_and_changes_lane(tmp_path):
    from ros_tools import demo

    from slip_core.io.bags import read_bag

    s = demo(tmp_path, steps=16, controller="deadbeat", model="3d", initial_vx=-1.0, initial_z=-1.0,
             lockstep=True, record=True, real_time_factor=0.1,  # 10x the deadline: this test is about the law
             sim_params={"perturb_schedule": "4:0:0:0:0.1:0"},
             controller_params={"lane_change": "9:0.03"})
    assert s["steps"] == 16 and s["falls"] == 0 and s["deadline_misses"] == 0
    apex = {a.step: a for a in read_bag(s["bag"]).messages["/slip/apex_state"]}
    ref = Deadbeat3D().x_star
    assert abs(apex[4].vy - 0.1) < 1e-9  # the push
    for k in (6, 7, 8):  # back on the lane two steps later
        assert abs(apex[k].y) < 1e-6 and abs(apex[k].vy) < 1e-6 and abs(apex[k].vx - ref[1]) < 1e-6
    for k in (11, 15):  # on the new lane two steps after the request
        assert abs(apex[k].y - 0.03) < 1e-6 and abs(apex[k].vy) < 1e-6
    # the run report measures against the run's own reference: the 3D gait on the current lane
    from slip_core.reports.run_report import analyze

    rep = analyze(read_bag(s["bag"]))
    dist = dict(zip(rep["series"]["step"], rep["series"]["distance_to_fixed_point"]))
    assert rep["reference"]["model"] == "3d" and rep["reference"]["lane_changes"] == {"9": 0.03}
    assert max(dist[k] for k in (0, 1, 2, 3, 6, 7, 8, 11, 15)) < 1e-6  # on its gait: about 0
    assert dist[4] > 0.01 and dist[9] > 0.01  # the push, and the lane moved under it


def test_the_stack_on_every_branch_recovers_a_push_the_local_law_has_no_answer_for(tmp_path):
    """vy + 0.45 m/s is outside the law's box and no local two-step solution exists (tests/test_deadbeat_branches.py);
    deadbeat-branches answers from the high hop's branch: up, then back on the gait two steps after the push."""
    from ros_tools import demo

    from slip_core.io.bags import read_bag

    s = demo(tmp_path, steps=8, controller="deadbeat-branches", model="3d", initial_vx=-1.0, initial_z=-1.0,
             lockstep=True, record=True,
             real_time_factor=0.1, sim_params={"perturb_schedule": "3:0:0:0:0.45:0"})
    assert s["steps"] == 8 and s["falls"] == 0 and s["deadline_misses"] == 0
    apex = {a.step: a for a in read_bag(s["bag"]).messages["/slip/apex_state"]}
    ref = Deadbeat3D().x_star
    assert abs(apex[3].vy - 0.45) < 1e-9  # the push
    assert apex[4].z > ref[4] + 0.3  # the hop: the branch's first step goes far from the gait ...
    for k in (5, 6, 7):  # ... and its second lands on it
        assert abs(apex[k].y) < 1e-6 and abs(apex[k].vy) < 1e-6 and abs(apex[k].vx - ref[1]) < 1e-6
        assert abs(apex[k].z - ref[4]) < 1e-6


def test_3d_surrogates_are_accurate(models_dir):
    """On fresh exact steps around the sprinter gait (another Sobol seed than the training set)."""
    from slip_core.artifacts.surrogate import load_model
    from slip_core.learning.datasets import sprinter_dataset
    from slip_core.physics.params import SPRINTER_3D

    ds = sprinter_dataset(SPRINTER_3D, 8, seed=123, progress=False)
    ok = ds.success
    x, y = np.hstack([ds.states[ok], ds.controls[ok]]), ds.next_states[ok]
    for name in ("p2-3d", "nn-3d"):
        m = load_model(name, models_dir, SPRINTER_3D)
        assert m.control_names == ("touchdown_angle", "azimuth", "stiffness_compression", "stiffness_decompression")
        assert m.output_names == ("dx", "vx", "dy", "vy", "z") == ds.output_names
    inside = np.array([load_model("nn-3d", models_dir, SPRINTER_3D).in_domain(r[:3], r[3:]) for r in x])
    err = load_model("nn-3d", models_dir, SPRINTER_3D).predict(x[inside]) - y[inside]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert inside.sum() > 100 and rmse[2] < 0.002 and rmse[3] < 0.005, rmse


@pytest.mark.parametrize("name", ["nlqr-nn-3d", "nlqr-p2-3d"])
def test_3d_nlqr_on_a_surrogate_stabilises_a_lateral_push(models_dir, name):
    from slip_core.control.factory import make_controller
    from slip_core.physics.maps import step
    from slip_core.physics.params import SPRINTER_3D

    ctl = make_controller(name, models_dir, SPRINTER_3D, model="3d")
    x = np.array([0.0, 8.2215, 0.0, 0.2, 0.886])
    for _ in range(6):
        c = ctl.solve(x, math.inf)  # budgets in real time: slip bench; this test is about the answers
        assert not c.fallback and c.reason == ""
        r = step(x, c.control(), SPRINTER_3D)
        assert r.success
        x = r.apex
    assert abs(x[2]) < 0.01 and abs(x[3]) < 0.02 and abs(x[1] - 8.2215) < 0.02


def test_a_push_below_the_laws_box_is_corrected_exactly_by_the_nlqr_step_then_the_law(models_dir):
    """Below the law's box the NLQR (on its 5^4 first grid) takes the first step, and its apex is one the law
    corrects exactly in two more (a budget short of outside_min_budget, ample for the NLQR on any machine)."""
    from slip_core.control.factory import make_controller
    from slip_core.physics.params import SPRINTER_3D

    ctl = make_controller("deadbeat", models_dir, SPRINTER_3D, model="3d")
    x = ctl.db.x_star.copy()
    x[[1, 4]] += (0.04, -0.007)  # 7 mm low: below the box's -3 mm
    paths = []
    for _ in range(3):
        c = ctl.solve(x, 0.9 * ctl.outside_min_budget)
        paths.append(ctl.last_path)
        apex, ok = ctl.db.rollout(x, np.asarray(c.control(), dtype=float).reshape(1, 1, 4))
        assert ok[0], paths
        x = apex[0, 0]
    assert paths[0] == "nlqr" and paths[1] in ("law", "plan"), paths
    # exact deadbeat: the Newton tolerance (1e-10) on the residual, and one more exact step of the plan
    assert np.linalg.norm((x - ctl.db.x_star)[1:]) < 1e-8, paths


def test_3d_deadbeat_outside_its_domain_falls_back_to_the_surrogate_nlqr(models_dir):
    from slip_core.control.factory import make_controller
    from slip_core.physics.params import SPRINTER_3D

    ctl = make_controller("deadbeat", models_dir, SPRINTER_3D, model="3d")
    x = ctl.db.x_star.copy()
    x[2] += 0.3  # 30 cm off the lane: no two-step law exists
    c = ctl.solve(x, 0.05)
    assert c.fallback and "NLQR on the 3D surrogate" in c.reason
    assert all(np.isfinite(c.control()))
