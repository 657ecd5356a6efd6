"""The exact step map agrees with a tight reference and conserves energy."""

import math

import numpy as np
import pytest

from slip_core.learning.datasets import paper_grid
from slip_core.physics.failures import Failure
from slip_core.physics.maps import energy, step, step_batch, trajectory
from slip_core.physics.params import SPRINTER_3D
from slip_core.physics.reference import reference_step


def test_whole_paper_grid_matches_reference(paper):
    """Every one of the 1080 inputs: same failure code, and next apex within 1e-8 relative."""
    s, c = paper_grid()
    res = step_batch(s, c, paper)
    worst = 0.0
    for i in range(len(s)):
        f, ref = reference_step((0.0, s[i, 0], 0.0, 0.0, s[i, 1]), (c[i, 0], 0.0, paper.stiffness, paper.stiffness),
                                paper, rtol=1e-13, atol=1e-13)
        assert int(f) == res.codes[i], (s[i], c[i], f, res.codes[i])
        if f == Failure.NONE:
            rel = np.abs(res.apex[i] - ref) / np.maximum(np.abs(ref), 1e-12)
            worst = max(worst, float(rel[[1, 4]].max()), float(rel[0]))
    assert worst < 1e-8
    assert int((res.codes == 0).sum()) == 164  # the paper's count


def test_energy_conserved_when_stiffness_constant(paper):
    s, c = paper_grid()
    res = step_batch(s, c, paper)
    ok = res.codes == 0
    e0 = np.array([energy(x, paper) for x in s[ok]])
    e1 = np.array([energy(a, paper) for a in res.apex[ok]])
    assert np.max(np.abs(e1 - e0) / e0) < 1e-9


def test_stiffness_switch_changes_energy_by_half_dk_delta_squared(paper):
    kc, kd = 10_000.0, 12_000.0
    r = step((2.04, 1.038), (math.radians(20), 0.0, kc, kd), paper)
    assert r.success
    delta = paper.leg_length - r.min_leg_length
    de = energy(r.apex, paper) - energy((2.04, 1.038), paper)
    assert de == pytest.approx(0.5 * (kd - kc) * delta**2, rel=1e-7)


def test_3d_step_matches_reference_off_plane():
    x = (0.1, 8.2, 0.05, 0.2, 0.9)
    u = (0.47, 0.08, 19_000.0, 18_000.0)
    r = step(x, u, SPRINTER_3D)
    f, ref = reference_step(x, u, SPRINTER_3D)
    assert r.success and f == Failure.NONE
    np.testing.assert_allclose(r.apex, ref, rtol=1e-8, atol=1e-9)


def test_2d_is_3d_in_the_plane(paper):
    a = step((2.5, 1.075), 0.4, paper)
    b = step((0.0, 2.5, 0.0, 0.0, 1.075), (0.4, 0.0, paper.stiffness, paper.stiffness), paper)
    np.testing.assert_array_equal(a.apex, b.apex)
    assert a.apex[2] == 0.0 and a.apex[3] == 0.0


def test_failures_are_values(paper):
    assert step((1.0, 0.9), math.radians(5), paper).failure == Failure.NO_TOUCHDOWN  # z < l0 cos(theta)
    assert step((0.5, 1.15), math.radians(60), paper).failure != Failure.NONE
    b = step_batch(np.array([[np.nan, 1.0], [2.04, 1.038]]), np.array([0.35, 0.35]), paper)
    assert b.codes[0] == Failure.NON_FINITE and b.codes[1] == Failure.NONE


@pytest.mark.parametrize(
    "state,control,match",
    [((np.nan, 1.0), 0.3, "finite"), ((2.0, np.inf), 0.3, "finite"), ((2.0, 1.0), 1.7, r"\(-pi/2, pi/2\)"),
     ((2.0, 1.0), (0.3, 0.0, -1.0, 1e4), "positive"), ((2.0, 1.0), float("nan"), "finite")],
)
def test_bad_input_raises_value_error(paper, state, control, match):
    with pytest.raises(ValueError, match=match):
        step(state, control, paper)


def test_zero_mass_rejected(paper):
    with pytest.raises(ValueError, match="mass"):
        paper.with_(mass=0.0)


def test_trajectory_events_consistent(paper):
    tr = trajectory((2.04, 1.038), math.radians(20), paper)
    r = tr.result
    assert tr.t[0] == 0.0 and tr.t[-1] == pytest.approx(r.t_apex)
    assert set(np.unique(tr.phase)) == {0, 1, 2, 3}
    stance = (tr.phase == 1) | (tr.phase == 2)
    foot = np.array([r.foot[0], 0.0, 0.0])
    legs = np.linalg.norm(tr.position[stance] - foot, axis=1)
    assert legs.max() <= paper.leg_length + 1e-9
    assert legs.min() == pytest.approx(r.min_leg_length)
    np.testing.assert_allclose(tr.position[-1][[0, 2]], r.apex[[0, 4]], rtol=1e-12)


# ---- issue 14: viscous leg damping in stance -------------------------------------------------------------
DAMPED_CASES = [((2.5, 1.075), (0.40, 0.0, 1e4, 1e4), 40.0), ((2.04, 1.038), (0.349, 0.0, 9e3, 1.2e4), 100.0),
                ((3.5, 1.12), (0.55, 0.0, 1.5e4, 1.1e4), 20.0), ((1.2, 1.05), (0.2, 0.0, 1e4, 1e4), 150.0),
                ((2.0, 1.1), (0.3, 0.0, 1e4, 1.3e4), 300.0)]


@pytest.mark.parametrize("x,u,c", DAMPED_CASES)
def test_damped_step_matches_the_reference_and_its_energy_balance(paper, x, u, c):
    """With c > 0 the kernel's next apex is the reference's, and the energy lost is exactly the damper's work
    plus the spring energy the massless leg still held at lift-off (both integrated by the reference)."""
    p = paper.with_(damping=c)
    r = step(x, u, p)
    e = {}
    f, ref = reference_step((0.0, x[0], 0.0, 0.0, x[1]), u, p, energy=e)
    assert r.success and f == Failure.NONE, (r.failure, f)
    np.testing.assert_allclose(r.apex[[1, 4]], ref[[1, 4]], rtol=1e-8)
    e0 = energy(x, p) + 0.0  # kinetic + potential at the apex
    lost_ref = e0 - energy(ref, p)
    assert e["damper_work"] > 0 and e["spring_energy_at_liftoff"] > 0
    kc, kd = u[2], u[3]
    switch = 0.5 * (kd - kc) * (p.leg_length - r.min_leg_length) ** 2  # stiffness switch at the bottom
    assert lost_ref == pytest.approx(e["damper_work"] + e["spring_energy_at_liftoff"] - switch, rel=1e-7)
    assert e0 - energy(r.apex, p) == pytest.approx(lost_ref, rel=1e-6)


def test_damped_lift_off_comes_before_rest_length(paper):
    """The ground cannot pull: with damping the foot leaves while the leg is still compressed."""
    from slip_core.physics.maps import trajectory

    p = paper.with_(damping=80.0)
    t = trajectory((2.5, 1.075), 0.4, p)
    lift = t.result.t_liftoff
    i = np.searchsorted(t.t, lift) - 1
    foot = np.array([*t.result.foot, 0.0])
    leg = np.linalg.norm(t.position[i] - foot)
    assert leg < p.leg_length - 1e-4
    assert energy(t.result.apex, p) < energy((2.5, 1.075), p)


def test_zero_damping_is_bit_identical_and_files_unchanged(paper):
    """damping = 0 takes today's code path to the bit, and a parameter dict without it stays as before."""
    assert "damping" not in paper.to_dict()
    assert paper.with_(damping=0.0).to_dict() == paper.to_dict()
    s, c = paper_grid()
    a = step_batch(s, c, paper)
    b = step_batch(s, c, paper.with_(damping=0.0))
    assert np.array_equal(a.apex, b.apex, equal_nan=True) and np.array_equal(a.codes, b.codes)
    d = step_batch(s, c, paper.with_(damping=1.0))
    ok = (a.codes == 0) & (d.codes == 0)
    assert ok.sum() > 100 and not np.array_equal(a.apex[ok], d.apex[ok])


def test_a_compiled_rollout_is_step_batch_step_after_step_to_the_bit():
    """maps.rollout runs the same kernel with the same admission as step_batch, one step after another: every
    schedule that succeeds has the same apexes to the bit, and the same schedules fail (out-of-bounds states,
    inadmissible controls, falls)."""
    from slip_core.control.deadbeat3d import Deadbeat3D
    from slip_core.physics.maps import rollout, step_batch

    db = Deadbeat3D()
    rng = np.random.default_rng(11)
    sch = np.tile(db.u_star, (400, 3, 1)) * (1.0 + rng.normal(0.0, 0.04, (400, 3, 4)))
    sch[::37, 1, 0] = 1.6  # |theta| >= pi/2 on the second step
    sch[::41, 0, 2] = -1.0  # a negative stiffness on the first
    x0 = db.x_star.copy()
    apexes, ok = rollout(x0, sch, db.params)
    states, alive = np.tile(x0, (400, 1)), np.ones(400, dtype=bool)
    for k in range(3):
        r = step_batch(states, sch[:, k], db.params, parallel=False)
        alive &= r.codes == 0
        assert np.array_equal(apexes[alive, k], r.apex[alive])
        assert np.all(np.isnan(apexes[~alive, k]))
        states = np.where(alive[:, None], r.apex, states)
    assert np.array_equal(ok, alive) and 0 < ok.sum() < 400
    assert not ok[::37].any() and not ok[::41].any()
    with pytest.raises(ValueError, match="schedules"):
        rollout(x0, sch[0], db.params)
