"""Exploration for identification, and surrogates learned from the robot's own bags."""

import json
import subprocess
import sys

import numpy as np
import pytest
from ros_tools import demo

from slip_core.control.command import Command
from slip_core.control.exploration import Exploration
from slip_core.io.bags import read_bag

EXPLORE = {"explore_sigma": 0.02, "explore_sigma_k": 0.03, "explore_seed": 5}


def applied(bag):
    """Return the (theta, k_d) the simulator applied at every step of a bag."""
    outs = sorted(read_bag(bag, ["/slip/step_outcome"]).messages["/slip/step_outcome"], key=lambda m: m.step)
    return np.array([(o.touchdown_angle, o.stiffness_decompression) for o in outs])


def test_exploration_is_seeded_per_step_zero_mean_and_bounded():
    cmd = Command.from_control((0.35, 0.0, 1e4, 1e4), controller="x", predicted_state=np.zeros(2), predicted_cost=0.0,
                               solve_time=0.0)
    e = Exploration(0.02, 0.05, seed=3)
    a = [e.apply(cmd, k) for k in range(2000)]
    assert [c.touchdown_angle for c in a[:5]] == [e.apply(cmd, k).touchdown_angle for k in range(5)]
    assert Exploration(0.02, 0.05, seed=4).apply(cmd, 0).touchdown_angle != a[0].touchdown_angle
    th = np.array([c.touchdown_angle for c in a]) - 0.35
    assert abs(th.mean()) < 0.002 and th.std() == pytest.approx(0.02, rel=0.1)
    assert all(c.reason == "explored" for c in a[:3])
    assert Exploration().apply(cmd, 7) is cmd
    with pytest.raises(ValueError):
        Exploration(angle_sigma=1.0)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """Three recorded lockstep runs: two explored alike on a damped plant, one on another plant."""
    out = {}
    for name, seed, plant in (("a", 5, {"plant.c": 20.0}), ("b", 5, {"plant.c": 20.0}), ("c", 6, {"plant.c": 40.0})):
        tmp = tmp_path_factory.mktemp(name)
        # a slow real-time factor gives each solve 4x the budget: on a busy machine a budget-cut search
        # would make two alike runs differ (lockstep still steps as soon as each command arrives)
        s = demo(tmp, steps=60, controller="nlqr-p2-kd", record=True, lockstep=True, run_id=f"learn-{name}",
                 real_time_factor=0.25,
                 controller_params=dict(EXPLORE, explore_seed=seed), sim_params=dict(plant, perturb_every=5))
        assert s["steps"] == 60 and s["bag"], s
        out[name] = s["bag"]
    return out


@pytest.mark.ros
def test_explored_runs_are_reproducible_and_recorded_as_applied(bags):
    a, b = applied(bags["a"]), applied(bags["b"])
    np.testing.assert_array_equal(a, b)  # same seed, same plant: the same applied commands, step for step
    assert np.std(a[:, 0]) > 0.005 and np.std(a[:, 1]) > 50.0  # the dither is in what was applied


@pytest.mark.ros
def test_train_from_bags_loads_through_the_checked_path(bags, tmp_path, paper):
    from slip_core.artifacts.manifest import read_manifest
    from slip_core.control.factory import make_controller

    out = tmp_path / "models"
    r = subprocess.run([sys.executable, "-m", "slip_core", "train", "--from-bags", bags["a"], bags["b"],
                        "--models", "p2,p2-kd,nn", "--out", str(out), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["bags"]["bags"] == ["learn-a", "learn-b"] and doc["bags"]["plant"] == "c=20"
    m = read_manifest(str(out))
    e = m["models"]["p2-kd"]
    assert e["bags"] == ["learn-a", "learn-b"] and e["design"] == "bags-kd" and e["n_train"] > 60
    assert m["datasets"]["bags-kd"]["sha256"] == e["dataset_sha256"]
    ctl = make_controller("nlqr-p2-kd", str(out), paper)  # the usual checked load
    cmd = ctl.solve(np.array([2.2, 1.05]))
    assert np.all(np.isfinite(cmd.control()))


@pytest.mark.ros
def test_bags_of_different_plants_are_refused_in_one_line(bags, tmp_path):
    r = subprocess.run([sys.executable, "-m", "slip_core", "train", "--from-bags", bags["a"], bags["c"],
                        "--models", "p2", "--out", str(tmp_path / "m")], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "bags of different plants" in r.stderr and "c=20" in r.stderr and "c=40" in r.stderr
    assert "--mix-plants" in r.stderr
    r = subprocess.run([sys.executable, "-m", "slip_core", "train", "--from-bags", bags["a"], bags["c"],
                        "--models", "p2", "--mix-plants", "--out", str(tmp_path / "m"), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["bags"]["plant"] == "mixed"


@pytest.mark.ros
def test_slip_learn_one_short_round_in_lockstep(tmp_path):
    """One round: a recorded, explored lockstep run on a damped plant, p2-kd fitted to it, evaluated on the plant."""
    out = tmp_path / "learn"
    # the theta-only oracle: the default (theta, k_d) one searches 9x the candidates and is what
    # tests/test_plant.py covers; this test is about the loop
    r = subprocess.run([sys.executable, "-m", "slip_core", "learn", "--plant", "c=40", "--rounds", "1",
                        "--steps-per-round", "40", "--initial-vx", "2.2", "--out", str(out), "--json",
                        "--oracle", "nlqr-exact@plant"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    c = json.loads(r.stdout)
    assert c["plant"] == "c=40" and len(c["rounds"]) == 1 and c["initial_vx"] == [2.2]
    row = c["rounds"][0]
    assert row["recorded_steps"] == 40 and 0.0 <= row["stabilized_pct"] <= 100.0
    assert c["oracle"]["name"] == "nlqr-exact@plant"
    assert c["oracle"]["stabilized_pct"] > c["paper_models"]["stabilized_pct"]  # the plant is not the model
    assert (out / "curve.png").stat().st_size > 10_000
    assert json.loads((out / "curve.json").read_text())["rounds"][0]["recorded_steps"] == 40
    from slip_core.artifacts.manifest import read_manifest

    e = read_manifest(row["models"])["models"]["p2-kd"]
    assert e["plant"] == "c=40" and e["bag_steps"] == 40 and len(e["bags"]) == 1
