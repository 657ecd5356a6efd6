"""The MuJoCo hopper as a plant: built from the same parameters, converging to the exact map, slipping where
friction cannot hold the leg, and usable wherever --plant is (offline rollouts, the simulator's parameters)."""

import math

import mujoco
import numpy as np
import pytest

from slip_core.physics.engine import EngineSettings, MujocoHopper, hopper_mjcf
from slip_core.physics.failures import Failure
from slip_core.physics.maps import step
from slip_core.physics.params import PAPER_2D, SPRINTER_3D
from slip_core.physics.plant import Plant

#: Exact successes of the paper's grid at small, medium and large speeds (vx, z, theta in deg; k_c = k_d = k).
GRID_SUCCESSES = [(1.0, 1.0, 15.0), (2.0, 1.075, 20.0), (3.0, 1.125, 30.0)]
#: From the default hopper towards the map: no slip, a lighter foot, a stiffer contact (contact >= 2 dt).
TOWARDS_THE_MAP = [EngineSettings(), EngineSettings(mu=10.0, foot_mass=0.01),
                   EngineSettings(mu=10.0, foot_mass=1e-4, contact=0.0002, dt=2e-5)]


def _state(vx, z):
    return [0.0, vx, 0.0, 0.0, z]


def _control(theta_deg, k=PAPER_2D.stiffness):
    return (math.radians(theta_deg), 0.0, k, k)


def test_the_model_is_written_from_the_same_parameters_as_the_map():
    p = PAPER_2D.with_(damping=40.0)
    e = EngineSettings(foot_mass=0.05, mu=0.7, contact=0.003, dt=2e-4)
    m = mujoco.MjModel.from_xml_string(hopper_mjcf(p, e))
    assert m.opt.timestep == e.dt and m.opt.gravity[2] == -p.gravity
    # body + nearly massless leg + foot: three float64 terms written with repr, so a few ulp of 100 kg at most
    assert sum(m.body_mass) == pytest.approx(p.mass, rel=1e-12)
    foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "foot")
    assert m.body_mass[foot] == pytest.approx(0.05 * p.mass)
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "spring")
    assert m.jnt_stiffness[j] == p.stiffness and m.dof_damping[m.jnt_dofadr[j]] == 40.0
    assert m.jnt_range[j][0] == pytest.approx(-(1 - p.collapse_ratio) * p.leg_length)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "foot")
    # the foot's contact sphere ends at rest length l0 below the hip
    assert -m.body_pos[foot][2] + m.geom_size[g][0] == pytest.approx(p.leg_length)
    assert m.geom_friction[g][0] == 0.7 and m.geom_solref[g][0] == 0.003


@pytest.mark.parametrize("vx,z,theta", GRID_SUCCESSES)
def test_the_engine_converges_to_the_exact_map_as_the_foot_lightens_and_the_contact_stiffens(vx, z, theta):
    exact = step(_state(vx, z), _control(theta), PAPER_2D)
    assert exact.success
    errors, times = [], []
    for e in TOWARDS_THE_MAP:
        r = MujocoHopper(PAPER_2D, e).step(_state(vx, z), _control(theta))
        if not r.success:  # the default hopper may slip or lose the step: that is the gap, not an error
            errors.append(math.inf)
            continue
        errors.append(float(np.max(np.abs(r.apex_2d - exact.apex_2d) / [1.0, 0.1])))  # m/s, and 10 cm
        times.append(max(abs(r.t_touchdown - exact.t_touchdown), abs(r.t_liftoff - exact.t_liftoff)))
    assert errors[0] > errors[1] > errors[2]
    # the finest setting: a 10 g foot moves the apex by its momentum share and the contact by its time constant
    assert errors[2] < 0.05 * (errors[1] if math.isfinite(errors[1]) else 1.0) + 0.02
    assert times[-1] < 2e-3  # events within a few contact time constants of the map's


def test_the_foot_slips_where_the_friction_cone_cannot_hold_the_leg():
    s = _state(4.0, 1.05)
    # at 40 deg the leg's force leans tan(40 deg) = 0.84 of the normal force at touchdown: beyond mu = 0.8
    assert MujocoHopper(PAPER_2D, EngineSettings(mu=0.8)).step(s, _control(40.0)).failure == Failure.FOOT_SLIPPED
    assert MujocoHopper(PAPER_2D, EngineSettings(mu=3.0)).step(s, _control(40.0)).success
    assert MujocoHopper(PAPER_2D, EngineSettings(mu=0.8)).step(_state(2.0, 1.075), _control(20.0)).success


def test_the_engine_answers_bad_and_impossible_steps_with_a_failure_code():
    h = MujocoHopper(PAPER_2D)
    assert h.step([0.0, math.nan, 0.0, 0.0, 1.0], _control(20.0)).failure == Failure.NON_FINITE
    assert h.step(_state(2.0, 1.0), _control(20.0, k=-1.0)).failure == Failure.NON_FINITE  # as step_batch's rows
    assert h.step([2.5, 1.1], _control(25.0)).apex_2d == pytest.approx(h.step(_state(2.5, 1.1), _control(25.0)).apex_2d)
    assert h.step(_state(2.0, 0.5), _control(20.0)).failure == Failure.NO_TOUCHDOWN  # apex below the leg
    r = h.step(_state(0.5, 1.0), _control(50.0, k=20_000.0))  # far forward at walking speed: thrown back
    assert r.failure in (Failure.FELL_BACKWARD, Failure.FOOT_SLIPPED)


def test_stepping_in_chunks_gives_the_same_step_as_one_engine_step_at_a_time():
    a, b = MujocoHopper(PAPER_2D), MujocoHopper(PAPER_2D)
    b.CHUNK = 1
    ra, rb = a.step(_state(2.5, 1.1), _control(25.0)), b.step(_state(2.5, 1.1), _control(25.0))
    assert ra.failure == rb.failure == Failure.NONE
    # the same engine steps in the same order: a chunk with an event is re-taken from its saved state
    assert np.array_equal(ra.apex, rb.apex) and ra.t_bottom == rb.t_bottom and ra.t_liftoff == rb.t_liftoff


def test_the_recorded_trace_is_the_engines_own_trajectory():
    r, tr = MujocoHopper(PAPER_2D).step(_state(2.5, 1.1), _control(25.0), record=True)
    assert r.success and set(np.unique(tr.phase)) == {0, 1, 2, 3}
    stance = (tr.phase == 1) | (tr.phase == 2)
    assert np.all(tr.foot[stance, 2] < 0.01)  # the foot on the ground in stance
    leg = np.linalg.norm(tr.body - tr.foot, axis=1)
    assert np.all(leg <= PAPER_2D.leg_length + 1e-3) and leg[stance].min() == pytest.approx(r.min_leg_length, abs=0.01)
    assert tr.body[-1, 2] == pytest.approx(r.apex[4], abs=1e-3)


def test_the_sprinter_hops_in_3d_and_a_sideways_leg_moves_it_sideways():
    from slip_core.physics.gaits import fit_sprinter_gait

    g = fit_sprinter_gait()
    s = [0.0, g.apex_speed, 0.0, 0.0, g.apex_height]
    u = g.control()
    h = MujocoHopper(SPRINTER_3D, EngineSettings(mu=10.0, foot_mass=0.01))  # at 8 m/s a 5 % foot skids
    straight = h.step(s, u)
    side = h.step(s, (u[0], math.radians(5.0), u[2], u[3]))
    assert straight.success and side.success
    assert abs(straight.apex[3]) < 1e-12  # no azimuth: no lateral speed
    assert side.apex[3] < -0.05  # the foot placed to the left pushes the body to the right


def test_the_engine_is_a_plant_option_with_a_one_line_refusal_for_bad_values():
    p = Plant.parse("engine=mujoco,foot_mass=0.02,mu=1.5")
    assert not p.off and p.engine_settings() == EngineSettings(foot_mass=0.02, mu=1.5)
    assert Plant.from_sim(p.sim_parameters()) == p and Plant.from_dict(p.to_dict()) == p
    assert p.options() == "engine=mujoco,foot_mass=0.02,mu=1.5"
    assert p.true_params(PAPER_2D) == PAPER_2D  # the engine is no scale error
    r = p.step([2.5, 1.1], _control(25.0), PAPER_2D, 0)
    assert r.success and abs(r.apex[2]) < 1e-12 and abs(r.apex[3]) < 1e-12  # a 2D step stays in its plane
    for bad, why in [("engine=bullet", "expected one of exact, mujoco"), ("foot_mass=0.7", "below 0.5"),
                     ("contact=0.0001", "at least 2 dt"), ("mu=0", "positive")]:
        with pytest.raises(ValueError, match=why):
            Plant.parse(bad)


@pytest.mark.ros
def test_the_simulator_node_steps_the_engine_records_the_plant_and_draws_the_engines_trajectory(tmp_path):
    from pathlib import Path

    from ros_tools import demo
    from rosbags.highlevel import AnyReader

    from slip_core.io.step_records import read_steps

    plant = {"plant.engine": "mujoco", "plant.foot_mass": 0.05, "plant.mu": 0.8}
    s = demo(tmp_path, steps=5, record=True, lockstep=True, sim_params={"markers": True, **plant})
    # misses are not this test's subject (a loaded machine gave one here; the real-time tests judge them against
    # the freeze probe): a step answered by the fallback is recorded as applied, and checked below all the same
    assert s["steps"] == 5 and s["falls"] == 0
    steps = read_steps([s["bag"]])
    assert steps.plant == Plant(engine="mujoco")  # the bag records the plant, and the learner reads it back
    # every recorded step is the engine's own: the same hop offline, from the apex and the command it applied (the
    # node's hop starts at its own x, this one at 0: a rounding of 1e-14 m, far below what moves an event by a step)
    p = steps.plant
    for k, (x, u, nxt) in enumerate(zip(steps.states, steps.controls, steps.next_states)):
        assert p.step(x, u, PAPER_2D, k).apex_2d == pytest.approx(nxt, abs=1e-9)
    # the markers draw the engine's trajectory: in stance the foot is where the engine has it, not at z = 0
    with AnyReader([Path(s["bag"])]) as r:
        conn = [c for c in r.connections if c.topic == "/slip/markers"]
        arrays = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conn)]
    feet = np.array([[a.markers[2].pose.position.x, a.markers[2].pose.position.z] for a in arrays])
    grounded = feet[feet[:, 1] < 0.01]
    assert len(grounded) > 10 and np.all(grounded[:, 1] > 0.0)  # the contact sphere's centre, above the ground


def test_the_3d_push_table_runs_the_exact_maps_schedule_on_the_engine():
    from slip_core.reports.push_recovery import push_recovery

    d = push_recovery((0.2,), {"light": "engine=mujoco,mu=10,foot_mass=0.01", "default": "engine=mujoco"})
    row = d["rows"][0]
    assert row["solved"] and row["exact"]["error"] < 1e-8  # deadbeat on its own map: corrected in two steps
    light = row["light"]
    # on the engine the schedule meets the engine's own bias (the gait is the map's fixed point, not the engine's);
    # it still corrects the push: closer than the uncorrected gait from the same pushed apex
    assert light["error"] < light["uncorrected_error"]
    assert d["unpushed_gait_error"]["light"]["error"] > 0.0
    assert row["default"]["failure"] == "step 1: FOOT_SLIPPED"  # at 8 m/s a 5 % foot skids on mu = 0.8


def test_the_markers_draw_the_step_the_plant_took_without_stepping_the_engine_again(monkeypatch):
    from slip_core.physics.plant import engine_hopper
    from slip_core.runtime.visual import engine_frames

    p, s, u = Plant(engine="mujoco"), _state(2.5, 1.1), _control(25.0)
    first = engine_frames(s, u, PAPER_2D, p)  # a step of its own, and from now on the hopper keeps its traces
    hopper = engine_hopper(PAPER_2D, p.engine_settings())
    assert hopper.keep_trace and first
    p.step(s, u, PAPER_2D, 0)  # the simulator's step
    monkeypatch.setattr(hopper, "step", lambda *a, **k: pytest.fail("the markers stepped the engine again"))
    again = engine_frames(s, u, PAPER_2D, p)
    assert again == first  # the same engine steps: the same frames
    stance = [f for f in again if f.stance]
    assert stance and all(0.0 < f.foot[2] < 0.01 for f in stance)  # the engine's foot, on its contact sphere
