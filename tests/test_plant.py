"""A plant that is not the model (damping, scale errors, actuation and sensing noise, delay, ground)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from slip_core.physics.maps import energy, step
from slip_core.physics.params import PAPER_2D
from slip_core.physics.plant import Plant
from slip_core.runtime.sim_loop import LoopConfig, SimLoop
from slip_core.runtime.simulation import SimConfig, Simulator


def test_all_options_off_is_the_exact_map_bit_for_bit():
    rng = np.random.default_rng(3)
    for seed in (0, 7):  # the seed alone turns nothing on
        plant = Plant(seed=seed)
        assert plant.off and plant.options() == ("" if seed == 0 else f"seed={seed}")
        for _ in range(200):
            x = (0.0, rng.uniform(0.5, 5), 0.0, 0.0, rng.uniform(0.95, 1.15))
            u = (rng.uniform(0.1, 0.9), 0.0, 1e4, 1e4)
            a, b = step(x, u, PAPER_2D), plant.step(x, u, PAPER_2D, 3)
            assert a.failure == b.failure and np.array_equal(a.apex, b.apex, equal_nan=True)
            assert np.array_equal(plant.sense(np.array(x), 3), np.array(x))


def test_simulator_and_rollout_unchanged_without_a_plant(models_dir):
    from slip_core.control.factory import make_controller
    from slip_core.control.rollout import rollout

    ctl = make_controller("nlqr-p2", models_dir, PAPER_2D)
    a = rollout(ctl, (1.5, 1.0), PAPER_2D, n_steps=8)
    b = rollout(ctl, (1.5, 1.0), PAPER_2D, n_steps=8, plant=Plant(seed=11))
    assert a.states == b.states and a.commands == b.commands


def test_parse_and_bounds_are_one_line():
    p = Plant.parse(["c=40,mass=1.1", "sense_z=0.002", "seed=4"])
    assert (p.damping, p.mass_scale, p.sense_z, p.seed) == (40.0, 1.1, 0.002, 4)
    assert p.options() == "c=40,mass=1.1,sense_z=0.002,seed=4"
    assert Plant.from_options(p.option_values()) == p
    assert p.true_params(PAPER_2D).matches(PAPER_2D.with_(mass=110.0, damping=40.0))
    for bad, msg in (("c=-1", "must be >= 0"), ("mass=3", r"in \[0.5, 2\]"), ("foo=1", "NAME one of"),
                     ("c=x", "is not a number"), ("delay=1", "beyond its bound")):
        with pytest.raises(ValueError, match=msg):
            Plant.parse(bad)


def test_noise_is_seeded_per_step_and_differs_between_seeds():
    a, b, c = (Plant(angle_noise=0.01, stiffness_noise=0.05, sense_vx=0.02, sense_z=0.003, ground=0.01, seed=s)
               for s in (1, 1, 2))
    u = (0.35, 0.0, 1e4, 1e4)
    assert a.applied(u, 5, PAPER_2D) == b.applied(u, 5, PAPER_2D) != c.applied(u, 5, PAPER_2D)
    assert a.applied(u, 5, PAPER_2D) != a.applied(u, 6, PAPER_2D)
    x = np.array([0.0, 2.5, 0.0, 0.0, 1.075])
    assert np.array_equal(a.sense(x, 9), b.sense(x, 9)) and not np.array_equal(a.sense(x, 9), c.sense(x, 9))
    assert a.ground_height(2) == b.ground_height(2) and abs(a.ground_height(2)) <= 0.01
    # one option never shifts another's draws: adding sensing noise leaves the actuation noise alone
    d = Plant(angle_noise=0.01, stiffness_noise=0.05, seed=1)
    assert d.applied(u, 5, PAPER_2D) == a.applied(u, 5, PAPER_2D)


def test_damping_loses_energy_and_scale_errors_change_the_step():
    x, u = (2.5, 1.075), (0.4, 0.0, 1e4, 1e4)
    nominal = step(x, u, PAPER_2D)
    damped = Plant(damping=40.0).step(x, u, PAPER_2D, 0)
    assert energy(damped.apex, PAPER_2D) < energy(nominal.apex, PAPER_2D) - 10.0
    heavy = Plant(mass_scale=1.1).step(x, u, PAPER_2D, 0)
    assert heavy.success and not np.allclose(heavy.apex, nominal.apex)
    stiff = Plant(stiffness_scale=1.2).step(x, u, PAPER_2D, 0)
    np.testing.assert_array_equal(stiff.apex, step(x, (0.4, 0.0, 1.2e4, 1.2e4), PAPER_2D).apex)


def test_uneven_ground_is_a_step_on_its_own_height():
    plant = Plant(ground=0.02, seed=3)
    h = plant.ground_height(0)
    x, u = np.array([0.0, 2.5, 0.0, 0.0, 1.075]), (0.4, 0.0, 1e4, 1e4)
    r = plant.step(x, u, PAPER_2D, 0)
    ref = step(x - np.array([0, 0, 0, 0, h]), u, PAPER_2D)
    assert r.success and r.apex[4] == pytest.approx(ref.apex[4] + h, abs=1e-12)


def test_simulator_publishes_sensed_apexes_and_honours_the_delay():
    plant = Plant(sense_vx=0.05, sense_z=0.005, delay=0.02, seed=2)
    sim = Simulator(SimConfig(plant=plant))
    loop = SimLoop(sim, LoopConfig())
    pa = loop.publish_apex(0.0)
    true = sim.state
    assert not np.array_equal(pa.apex.state, true)
    np.testing.assert_array_equal(pa.apex.state, plant.sense(true, 0) * [0, 1, 0, 0, 1] + [0, 0, 0, 0, 0])
    u = (0.35, 0.0, 1e4, 1e4)
    late = loop.on_command(pa.deadline - 0.01, 0, u)  # before the deadline, after deadline - delay
    assert not late.accepted and "minus the actuation delay (20 ms)" in late.reason
    sim2 = Simulator(SimConfig(plant=plant))
    loop2 = SimLoop(sim2, LoopConfig())
    pa2 = loop2.publish_apex(0.0)
    assert loop2.on_command(pa2.deadline - 0.03, 0, u).accepted


def test_slip_step_takes_a_plant_and_refuses_a_bad_one_in_one_line():
    base = [sys.executable, "-m", "slip_core", "step", "--vx", "2.5", "--z", "1.075", "--touchdown-angle", "0.4",
            "--json"]
    a = json.loads(subprocess.run(base, capture_output=True, text=True, check=True).stdout)
    b = json.loads(subprocess.run(base + ["--plant", "c=40"], capture_output=True, text=True, check=True).stdout)
    assert b["plant"] == "c=40" and b["next_apex"]["vx"] < a["next_apex"]["vx"]
    r = subprocess.run(base + ["--plant", "c=40,mass=9"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "mass=9" in r.stderr


def test_the_oracle_predicts_the_plant_and_is_the_exact_nlqr_on_the_model(models_dir):
    from slip_core.control.factory import make_controller
    from slip_core.control.oracle import make_oracle

    x = np.array([2.3, 1.06])
    a = make_oracle("nlqr-exact@plant", PAPER_2D, Plant()).solve(x)
    b = make_controller("nlqr-exact", models_dir, PAPER_2D).solve(x)
    assert a.control() == b.control()  # on the model itself the oracle is nlqr-exact
    plant = Plant(mass_scale=1.1, damping=30.0)
    c = make_oracle("nlqr-exact-kd@plant", PAPER_2D, plant).solve(x)
    true = plant.step(x, c.control(), PAPER_2D, 0)
    np.testing.assert_allclose(c.predicted_state, true.apex_2d, rtol=1e-9)  # it knows the true map
    d = make_oracle("deadbeat@plant", PAPER_2D, plant).solve(x)
    x_star = np.array([2.040249, 1.038])
    np.testing.assert_allclose(plant.step(x, d.control(), PAPER_2D, 0).apex_2d, x_star, rtol=1e-4)


def test_bag_fitted_controllers_fall_back_to_the_paper_models(models_dir, paper):
    from slip_core.reports.evaluation import build_labelled

    ctl = build_labelled("nlqr-p2-kd@bags", {"": models_dir, "bags": models_dir}, paper, Plant())
    assert ctl.name == "nlqr-p2-kd" and ctl.fallback.name == "nlqr-p2-kd" and ctl.fallback is not ctl
    with pytest.raises(ValueError, match="NAME@bags"):
        build_labelled("nlqr-p2@bags", {"": models_dir, "bags": None}, paper, Plant())
