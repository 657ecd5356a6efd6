"""Controllers answer every state, within budget, and correct the gait."""

import math

import numpy as np
import pytest

from slip_core.control.deadbeat2d import Deadbeat2D
from slip_core.control.factory import CONTROLLER_NAMES, make_controller
from slip_core.control.lqr import InfiniteHorizonLQR, OneStepLQR
from slip_core.control.regulator import paper_regulator
from slip_core.physics.maps import step, step_batch
from slip_core.physics.params import PAPER_2D


@pytest.fixture(scope="module")
def ctls(models_dir):
    return {n: make_controller(n, models_dir, PAPER_2D) for n in CONTROLLER_NAMES}


def _linear_cost(c, dx, du):
    """One-step cost of du at dx on the controller's own linearisation (Bhounsule et al., eq. 5)."""
    reg = c.reg
    x_next = reg.x0 + c.A @ dx + c.B @ du
    return float(reg.cost(x_next[None, :], (reg.u0 + du)[None, :])[0])


def test_dlqr_answer_minimises_the_one_step_cost_on_the_linearised_map():
    reg = paper_regulator(PAPER_2D)
    c = OneStepLQR(reg)
    assert c.solve(reg.x0).touchdown_angle == pytest.approx(math.radians(20))
    for dx in ([0.1, -0.01], [-0.3, 0.02], [0.05, 0.005]):
        dx = np.asarray(dx)
        du = c.solve(reg.x0 + dx).touchdown_angle - reg.u0
        best = _linear_cost(c, dx, du)
        for h in (1e-3, -1e-3, 1e-2, -1e-2):  # any other angle costs more
            assert _linear_cost(c, dx, du + h) > best


def test_dare_lqr_solves_the_riccati_equation():
    """P is the cost-to-go: x'Px = x'Qx + u'Ru + x+'Px+ with u = -Kx (the energy mode, eigenvalue 1, is
    uncontrollable with theta alone, so neither gain drives x to x*: see docs/reproduction.md)."""
    reg = paper_regulator(PAPER_2D)
    one, dare = OneStepLQR(reg), InfiniteHorizonLQR(reg)
    a, b, q, r, p = dare.A, dare.B, dare.Q, dare.R, dare.P
    riccati = a.T @ p @ a - p - a.T @ p @ b @ np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a) + q
    eps = np.finfo(float).eps
    rho = np.max(np.abs(np.linalg.eigvals(a - b @ dare.K)))
    assert rho <= 1.0 + 1e-9
    # Tolerances from error bounds, not from one machine's bits (LAPACK's kernels differ between machines).
    # A backward-stable solver leaves a residual of order eps ||P|| times the conditioning of the Riccati
    # operator, 1 / (1 - rho^2) for the closed loop's slowest mode: here the energy mode, rho = 1 - 2.5e-7,
    # so the residual is ~2e-2 on ||P|| ~ 4e7, six orders of magnitude above eps ||P||.
    res = np.linalg.norm(riccati, 2)
    assert res <= 16 * eps * np.linalg.norm(p, 2) / (1.0 - min(rho, 1.0 - eps) ** 2)
    for x in (np.array([0.1, -0.01]), np.array([-0.2, 0.0])):
        u = -dare.K @ x
        xn = a @ x + b @ u
        terms = (x @ p @ x, x @ q @ x, u @ r @ u, xn @ p @ xn)
        # x'Px - (x'Qx + u'Ru + x+'Px+) = -x' Ric(P) x (K's own error enters at second order only), plus the
        # rounding of four 2x2 quadratic forms
        bound = (x @ x) * res + 32 * eps * sum(abs(t) for t in terms)
        assert abs(terms[0] - (terms[1] + terms[2] + terms[3])) <= bound
    assert not np.allclose(one.K, dare.K, rtol=1e-3)  # two different laws
    assert dare.solve(reg.x0).touchdown_angle == pytest.approx(math.radians(20))


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
@pytest.mark.parametrize("bad", [[np.nan, 1.0], [2.0, np.inf], [40.0, 3.0], [2.0, -1.0]])
def test_bad_states_get_a_declared_fallback_never_an_exception(ctls, name, bad):
    cmd = ctls[name].solve(bad, 0.1)
    assert all(math.isfinite(v) for v in cmd.control())
    if not all(math.isfinite(v) for v in bad) or bad[1] <= 0:
        assert cmd.fallback and cmd.reason


@pytest.mark.parametrize("name", ["nlqr-p2", "nlqr-gp", "nlqr-nn", "nlqr-exact"])
def test_nlqr_stabilises_paper_rollout(ctls, name):
    x = np.array([2.5, 1.075])
    ctl = ctls[name]
    ctl.reset()
    for _ in range(5):
        cmd = ctl.solve(x, math.inf)  # no wall-clock budget: real-time budgets are slip bench's; this is about answers
        assert 5.0 <= math.degrees(cmd.touchdown_angle) <= 60.0 and not cmd.fallback and cmd.reason == ""
        r = step(x, cmd.control(), PAPER_2D)
        assert r.success, r.failure
        x = r.apex_2d


def test_exact_nlqr_finds_the_narrow_window(ctls):
    """At (1.0, 0.95) the feasible theta window is ~0.6 deg wide; the search must land in it."""
    th = np.radians(np.linspace(5, 60, 20001))
    ok = step_batch(np.tile([1.0, 0.95], (th.size, 1)), th, PAPER_2D).codes == 0
    width = math.degrees(th[ok].max() - th[ok].min())
    assert 0.3 < width < 1.0
    cmd = ctls["nlqr-exact"].solve([1.0, 0.95], math.inf)
    assert step([1.0, 0.95], cmd.control(), PAPER_2D).success


@pytest.mark.parametrize("name", ["nlqr-exact", "nlqr-exact-kd", "deadbeat"])
def test_exact_search_on_two_threads_gives_the_serial_answers(name, models_dir):
    """solver_threads: rows interleaved over two threads are each computed as serially, so every command
    (the narrow window at (1.0, 0.95) and the deadbeat's exact fallback included) is the same bits."""
    from slip_core.physics.maps import RowThreads

    serial = make_controller(name, models_dir, PAPER_2D)
    threaded = make_controller(name, models_dir, PAPER_2D, threads=2)
    states = [(1.0, 0.95), (2.5, 1.075), (0.6, 1.12), (4.5, 0.96), (3.3, 1.01)]
    for s in states:
        a, b = serial.solve(s, math.inf), threaded.solve(s, math.inf)
        assert a.control() == b.control() and a.fallback == b.fallback
    rows = RowThreads(3, min_rows=4)
    seen = []
    rows.map_rows(lambda r: seen.extend(range(10)[r]), 10)
    assert sorted(seen) == list(range(10))  # a partition: every row once


def test_two_paper_conditions_admit_no_step_at_all():
    """(0.5, 0.95) and (0.5, 0.975): no theta in 1..75 deg and no k_c, k_d in 2.5..40 kN/m works."""
    import itertools

    g = np.array(list(itertools.product(np.radians(np.linspace(1, 75, 150)), np.linspace(2500, 40000, 16),
                                        np.linspace(2500, 40000, 16))))
    full = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1], g[:, 2]])
    for x in ([0.5, 0.95], [0.5, 0.975]):
        assert not np.any(step_batch(np.tile(x, (len(g), 1)), full, PAPER_2D).codes == 0)


def test_budget_is_respected_with_best_answer_so_far(ctls):
    full = ctls["nlqr-exact"].solve([2.5, 1.075], budget=math.inf)
    ctls["nlqr-exact"].reset()
    cmd = ctls["nlqr-exact"].solve([2.5, 1.075], budget=0.002)
    assert math.isfinite(cmd.touchdown_angle) and not cmd.fallback
    assert full.reason == "" and cmd.reason.startswith("budget: best of 1 of ")  # stopped after the first stage
    assert cmd.predicted_cost >= full.predicted_cost


def test_deadbeat_newton_corrects_in_one_step():
    db = Deadbeat2D()
    for x in ([2.5, 1.075], [1.6, 1.0], [3.0, 1.1]):
        r = db.solve(np.array(x))
        assert r.ok, r.reason
        nxt = step(x, tuple(r.control), PAPER_2D)
        np.testing.assert_allclose(nxt.apex_2d, db.x_star, atol=1e-8)
        assert r.control[2] + r.control[3] == pytest.approx(2 * PAPER_2D.stiffness)  # the synergy


def test_deadbeat_law_converges_within_two_steps(ctls):
    ctl = ctls["deadbeat"]
    x_star = ctl.x_star
    for x0 in ([2.5, 1.075], [1.5, 1.0], [3.5, 1.05]):
        x = np.array(x0)
        for _ in range(2):
            cmd = ctl.solve(x)
            assert not cmd.fallback
            x = step(x, cmd.control(), PAPER_2D).apex_2d
        assert np.all(np.abs(x - x_star) <= 0.01 * x_star)


def test_deadbeat_outside_domain_falls_back_to_nlqr(ctls):
    cmd = ctls["deadbeat"].solve([7.0, 1.05])  # beyond the tabulated box (vx <= 5.5)
    assert cmd.fallback and "domain" in cmd.reason


def test_stiffness_nlqr_uses_stiffness(ctls):
    cmd = ctls["nlqr-nn-kd"].solve([2.5, 1.075])
    assert cmd.stiffness_decompression != pytest.approx(PAPER_2D.stiffness, rel=1e-3)


def test_model_of_other_parameters_is_refused(models_dir):
    from slip_core.artifacts.manifest import ModelFileError

    with pytest.raises(ModelFileError):
        make_controller("nlqr-p2", models_dir, PAPER_2D.with_(mass=90.0))


def test_law_interpolation_equals_scipy(models_dir):
    from scipy.interpolate import RegularGridInterpolator

    from slip_core.artifacts.laws import LAW_NAME_2D, load_law

    law = load_law(LAW_NAME_2D, models_dir, PAPER_2D)
    ref = RegularGridInterpolator((law.grid_vx, law.grid_z), law.controls, bounds_error=False, fill_value=np.nan)
    rng = np.random.default_rng(0)
    for s in np.column_stack([rng.uniform(0.2, 5.6, 300), rng.uniform(0.88, 1.22, 300)]):
        a, b = law(s), ref(s[None, :])[0]
        if a is None:
            assert not np.all(np.isfinite(b))
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12)


def test_deadbeat_keeps_the_narrow_window_condition_with_the_exact_search(ctls):
    """(1.0, 0.95): the surrogate's answer slows the hopper below its data and it falls two steps later;
    the exact check sends the answer to the exact-map NLQR, which finds the 0.6 deg window."""
    ctl = ctls["deadbeat"]
    ctl.reset()
    x = np.array([1.0, 0.95])
    for _ in range(5):
        cmd = ctl.solve(x, math.inf)
        r = step(x, cmd.control(), PAPER_2D)
        assert r.success, (x, cmd.reason)
        x = r.apex_2d
    assert "nlqr-exact" in ctl.solve(np.array([1.0, 0.95]), math.inf).reason


def test_presolve_answers_inside_the_trust_region_by_first_order_correction(models_dir):
    """Inside the trust region the corrected pre-solve is the solve to first order; outside it solves again."""
    from slip_core.control.presolve import PreSolving

    inner = make_controller("nlqr-p2", models_dir, PAPER_2D)
    ps = PreSolving(make_controller("nlqr-p2", models_dir, PAPER_2D), trust=0.01)
    first = ps.solve([2.5, 1.075], math.inf)
    ps.prepare(first)
    x_hat = np.asarray(first.predicted_state)
    near = x_hat + np.array([0.004, 0.0004])  # inside 0.01 m/s, 1 mm
    c = ps.solve(near, math.inf)
    assert c.reason.startswith("pre-solved") and ps.hits == 1
    inner.reset()
    exact = inner.solve(near, math.inf)
    assert c.touchdown_angle == pytest.approx(exact.touchdown_angle, abs=math.radians(0.02))
    ps.prepare(c)
    far = np.asarray(c.predicted_state) + np.array([0.2, 0.0])
    assert not ps.solve(far, math.inf).reason.startswith("pre-solved") and ps.misses == 2


@pytest.mark.parametrize("name", ["nlqr-p2", "nlqr-nn", "nlqr-exact"])
def test_a_probe_warms_without_changing_the_controllers_state(ctls, name):
    """keep_warm probes the last apex between real ones (on a 2 ms budget): the next real solve must start from
    the state a run without probes has, or a recorded run no longer replays bit for bit."""
    from slip_core.control.command import probe

    ctl = ctls[name]
    ctl.reset()
    ctl.solve(np.array([2.5, 1.075]), math.inf)
    before = ctl._warm.copy()
    probe(ctl, np.array([2.3, 1.06]), 1e-9)  # cut after the first, coarse stage
    assert np.array_equal(ctl._warm, before)
    ctl.solve(np.array([2.3, 1.06]), 1e-9)  # the same solve without probe moves the warm start
    assert not np.array_equal(ctl._warm, before)


def _search_problem(a, feasible=lambda th: np.ones(th.shape, dtype=bool)):
    """The paper's regulator with a synthetic map: x_next = x0 + (a(theta), 0), feasible where ``feasible(theta)``
    (everywhere by default); counts rows."""
    reg = paper_regulator(PAPER_2D)
    rows = []

    def evaluate(grid):
        rows.append(len(grid))
        x = np.tile(reg.x0, (len(grid), 1))
        x[:, 0] += a(grid[:, 0])
        return x, feasible(grid[:, 0])

    return reg, evaluate, rows


def test_local_first_search_answers_a_single_basin_locally_as_the_global_search_would():
    """A warm start in the basin: the local stage is certified, with far fewer map rows than the global search,
    and its cost is the global's to within the final grid's resolution (the bound below, not a printed value)."""
    from slip_core.control.nlqr import EXACT_GLOBAL_SEARCH, EXACT_SEARCH

    th_m, slope = math.radians(25.0), 3.0
    reg, evaluate, rows = _search_problem(lambda th: slope * (th - th_m))
    local = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, np.array([math.radians(24.0)]))
    local_rows = sum(rows)
    rows.clear()
    glob = EXACT_GLOBAL_SEARCH.run(evaluate, reg, 0.0, math.inf, None)
    assert local.local and not glob.local
    assert local_rows < sum(rows) / 2
    # J'' = 2 (slope^2 + R); each answer is within half a final cell of the minimiser, so J - J_min <= J'' cell^2 / 8
    cell = EXACT_GLOBAL_SEARCH.first_spacing(reg.bounds)[0] * (2 / 15) ** 3
    bound = 2 * (slope**2 + 0.1) * cell**2 / 8
    assert abs(local.cost - glob.cost) <= 2 * bound + 1e-15


def test_a_scan_point_inside_the_local_box_is_one_more_local_candidate_not_a_rival_basin():
    """The minimiser sits on a scan point, half a cell from the local grid's points on either side: the scan
    beats the local grid there, yet says nothing of another basin, so the answer is certified locally, and
    Brent (no local grid row is its middle: no parabola) refines it to the zoom stages' resolution in few map rows."""
    from slip_core.control.nlqr import BRENT_MAX_EVALUATIONS, EXACT_SEARCH

    reg, _, _ = _search_problem(lambda th: 0.0 * th)
    box = reg.bounds
    scan = np.linspace(box[0, 0], box[0, 1], EXACT_SEARCH.scan)
    h = EXACT_SEARCH.global_search.first_spacing(box)[0]
    s = scan[np.argmin(np.abs(scan - math.radians(25.0)))]
    slope, q, r, u0 = 3.0, reg._q[0], reg._r[0], reg.u0[0]
    th_m = ((q * slope**2 + r) * s - r * u0) / (q * slope**2)  # J = q (slope (th - th_m))^2 + r (th - u0)^2: min at s
    reg, evaluate, rows = _search_problem(lambda th: slope * (th - th_m))
    out = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, np.array([s + 0.5 * h]))
    assert out.local
    assert abs(out.u[0] - s) <= EXACT_SEARCH.resolution(np.array([h]))[0]
    assert sum(rows) <= 2 * EXACT_SEARCH.cells + 1 + EXACT_SEARCH.scan + BRENT_MAX_EVALUATIONS


def _true_minimiser(reg, a, lo, hi):
    """Return the minimiser (rad) of the synthetic problem's cost over [lo, hi], to 1e-12 (scipy's bounded Brent)."""
    from scipy.optimize import minimize_scalar

    def j(th):
        x = np.tile(reg.x0, (1, 1))
        x[:, 0] += a(np.array([th]))
        return float(reg.cost(x, np.array([[th]]))[0])

    return minimize_scalar(j, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12}).x


@pytest.mark.parametrize("shape", ["quadratic", "skewed"])
def test_parabolic_stencils_refine_a_certified_answer_to_the_resolution_in_few_calls(shape):
    """From the local grid's best three points, three-row stencils reach the zoom stages' resolution: for a
    quadratic cost the grid's vertex is exact, so two stencils (one to check, one at the resolution) suffice;
    for a skewed one the answer is still within the resolution of the true minimiser (bounded by scipy to 1e-12),
    in fewer rows than the zoom stages' 3 x 16."""
    from slip_core.control.nlqr import EXACT_SEARCH, PARABOLA_MAX_STENCILS

    th_m, slope = math.radians(25.0), 3.0
    a = ((lambda th: slope * (th - th_m)) if shape == "quadratic"
         else (lambda th: slope * (th - th_m) + 40.0 * (th - th_m) ** 2 + 300.0 * (th - th_m) ** 3))
    reg, evaluate, rows = _search_problem(a)
    out = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, np.array([math.radians(24.0)]))
    h = EXACT_SEARCH.global_search.first_spacing(reg.bounds)[0]
    assert out.local and (out.stages, out.planned) == (2, 2)
    true = _true_minimiser(reg, a, th_m - 2 * h, th_m + 2 * h)
    assert abs(out.u[0] - true) <= EXACT_SEARCH.resolution(np.array([h]))[0]
    first = 2 * EXACT_SEARCH.cells + 1 + EXACT_SEARCH.scan
    if shape == "quadratic":
        assert rows == [first, 3, 3]
    else:
        assert rows[0] == first and all(r == 3 for r in rows[1:]) and len(rows) <= 1 + PARABOLA_MAX_STENCILS
        assert sum(rows[1:]) < 3 * 16


def test_parabolic_stencils_hand_over_to_brent_at_the_edge_of_the_feasible_window():
    """The step fails a twentieth of a grid cell past the minimiser: the stencils meet an infeasible row (or the
    grid's neighbour is one), so bounded Brent refines instead; the answer is feasible and within the resolution."""
    from slip_core.control.nlqr import EXACT_SEARCH

    th_m, slope = math.radians(25.0), 3.0
    reg, _, _ = _search_problem(lambda th: 0.0 * th)
    h = EXACT_SEARCH.global_search.first_spacing(reg.bounds)[0]
    edge = th_m + 0.05 * h
    a = (lambda th: slope * (th - th_m))
    reg, evaluate, rows = _search_problem(a, feasible=lambda th: th <= edge)
    out = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, np.array([math.radians(24.0)]))
    assert out.local and math.isfinite(out.cost) and out.u[0] <= edge
    true = _true_minimiser(reg, a, th_m - 2 * h, edge)
    assert abs(out.u[0] - true) <= EXACT_SEARCH.resolution(np.array([h]))[0]
    assert any(r == 1 for r in rows[1:])  # Brent's one-row evaluations took over


def test_a_local_first_search_refuses_an_unknown_refinement_in_one_line():
    import dataclasses

    from slip_core.control.nlqr import EXACT_SEARCH

    with pytest.raises(ValueError, match="refine='newton': expected one of parabola, brent, zoom"):
        dataclasses.replace(EXACT_SEARCH, refine="newton")


def test_a_parabola_vertex_is_none_where_the_three_points_are_not_convex():
    from slip_core.control.nlqr import parabola_vertex

    assert parabola_vertex(np.array([0.0, 1.0, 2.0]), np.array([1.0, 0.0, 1.0])) == pytest.approx(1.0)
    assert parabola_vertex(np.array([0.0, 1.0, 3.0]), np.array([4.0, 1.0, 1.0])) == pytest.approx(2.0)  # (u - 2)^2
    assert parabola_vertex(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 0.0])) is None  # concave
    assert parabola_vertex(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 2.0])) is None  # a line
    assert parabola_vertex(np.array([0.0, 1.0, 2.0]), np.array([1.0, 0.0, math.inf])) is None


def test_a_spent_budget_stops_the_refinement_and_keeps_the_local_grids_best():
    """With no time left after the local grid, the refinement takes no step: the answer is the grid's best, and the
    search says it ran 1 of its 2 stages (the NLQR's reason then names the cut)."""
    import time

    from slip_core.control.nlqr import EXACT_SEARCH

    reg, evaluate, rows = _search_problem(lambda th: 3.0 * (th - math.radians(25.0)))
    warm = np.array([math.radians(24.0)])
    out = EXACT_SEARCH.run(evaluate, reg, time.perf_counter(), 1e-9, warm)
    assert out.local and (out.stages, out.planned) == (1, 2)
    assert rows == [2 * EXACT_SEARCH.cells + 1 + EXACT_SEARCH.scan]  # one batch: the local grid and the scan
    full = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, warm)
    assert (full.stages, full.planned) == (2, 2) and full.cost <= out.cost


@pytest.mark.parametrize("warm_deg,why", [(45.0, "a better basin elsewhere"), (12.0, "the best is past the local box")])
def test_local_first_search_goes_global_when_the_local_answer_is_not_certified(warm_deg, why):
    """Two basins (theta 25 and 45 deg, the first cheaper): from 45 deg the scan sees the better one; from 12 deg
    the local box's best is its edge.  Either way the global search runs and finds 25 deg."""
    from slip_core.control.nlqr import EXACT_GLOBAL_SEARCH, EXACT_SEARCH

    t1, t2 = math.radians(25.0), math.radians(45.0)
    reg, evaluate, _ = _search_problem(lambda th: 3.0 * (th - t1) * (th - t2))
    out = EXACT_SEARCH.run(evaluate, reg, 0.0, math.inf, np.array([math.radians(warm_deg)]))
    glob = EXACT_GLOBAL_SEARCH.run(evaluate, reg, 0.0, math.inf, None)
    assert not out.local, why
    assert abs(math.degrees(out.u[0]) - 25.0) < 1.0
    assert out.cost <= glob.cost + 1e-12


def test_exact_nlqr_counts_its_local_and_global_solves(models_dir):
    """The first solve has no warm start (global); near the gait the next ones are certified locally."""
    ctl = make_controller("nlqr-exact", models_dir, PAPER_2D)
    x = np.array([2.5, 1.075])
    for _ in range(4):
        cmd = ctl.solve(x, math.inf)
        x = step(x, cmd.control(), PAPER_2D).apex_2d
    stats = ctl.stats()
    assert stats["global_searches"] >= 1 and stats["local_certified"] >= 1
    assert stats["global_searches"] + stats["local_certified"] == 4


def _linear_4u_problem(shift):
    """The 3D NLQR's regulator on a linear map x_next = x0 + A (u - u0 - shift): (reg, evaluate, A, rows)."""
    from slip_core.control.nlqr import Q_3D
    from slip_core.control.regulator import Regulator
    from slip_core.physics.maps import CONTROL_NAMES
    from slip_core.physics.params import SPRINTER_3D, RegulatorWeights

    k = SPRINTER_3D.stiffness
    u0 = np.array([0.48, 0.0, k, k])
    bounds = np.column_stack([u0 - (0.05, 0.2, 0.25 * k, 0.25 * k), u0 + (0.07, 0.2, 0.3 * k, 0.3 * k)])
    reg = Regulator(SPRINTER_3D, np.array([8.2, 0.0, 0.0, 0.886]), CONTROL_NAMES, u0, bounds,
                    RegulatorWeights(state=Q_3D, control=(0.1,)))
    a = np.array([[-20.0, 0.0, 1e-4, -2e-4], [0.0, 0.3, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0], [0.5, 0.0, 2e-6, 3e-6]])
    rows = []

    def evaluate(u):
        rows.append(len(u))
        return reg.x0 + (u - u0 - shift) @ a.T, np.ones(len(u), dtype=bool)

    return reg, evaluate, a, rows


def _least_squares_reference(reg, a, shift, box):
    """Return the bounded linear least-squares minimiser of the regulator's cost (scipy's lsq_linear)."""
    from scipy.optimize import lsq_linear

    sq, sr = np.sqrt(reg._q), np.sqrt(reg._r)
    m = np.vstack([sq[:, None] * a, np.diag(sr)])
    b = np.concatenate([sq * (a @ (reg.u0 + shift)), sr * reg.u0])
    return lsq_linear(m, b, bounds=(box[:, 0], box[:, 1]), tol=1e-14).x


@pytest.mark.parametrize("shift_theta,bound", [(0.02, False), (0.2, True)])
def test_gauss_newton_search_reaches_the_bounded_least_squares_minimum(shift_theta, bound):
    """On a linear map the cost is a bounded linear least squares: Gauss-Newton from the 5^4 grid's best reaches
    scipy's lsq_linear minimiser (inside the box, and with theta held at its bound when the minimum lies past it),
    where the zoom's 3 x 5^4 more candidates stop at their resolution, with a higher cost."""
    from slip_core.control.nlqr import FALLBACK_SEARCH_4U, FALLBACK_ZOOM_4U

    shift = np.array([shift_theta, 0.05, 300.0, -500.0])
    reg, evaluate, a, rows = _linear_4u_problem(shift)
    box = reg.bounds
    ref = _least_squares_reference(reg, a, shift, box)
    assert (abs(ref[0] - box[0, 1]) < 1e-12) == bound
    gn = FALLBACK_SEARCH_4U.run(evaluate, reg, 0.0, math.inf, None, box)
    gn_rows, zoom = sum(rows), FALLBACK_ZOOM_4U.run(evaluate, reg, 0.0, math.inf, None, box)
    span = box[:, 1] - box[:, 0]
    # forward differences are exact on a linear map: one step lands on the minimiser, to rounding
    assert np.max(np.abs((gn.u - ref) / span)) < 1e-9
    j_ref = reg.cost(evaluate(ref[None])[0], ref[None])[0]
    assert gn.cost <= j_ref * (1 + 1e-9) + 1e-15 and zoom.cost > gn.cost
    assert gn_rows < sum(rows) - gn_rows  # and in fewer model rows than the zoom


def test_gauss_newton_search_without_time_keeps_the_first_grids_best():
    """With the budget spent, no Gauss-Newton step starts: the answer is the first grid's best."""
    import time

    from slip_core.control.nlqr import FALLBACK_SEARCH_4U

    reg, evaluate, _, rows = _linear_4u_problem(np.array([0.02, 0.05, 300.0, -500.0]))
    first = FALLBACK_SEARCH_4U.first.run(evaluate, reg, 0.0, math.inf, None, reg.bounds)
    rows.clear()
    out = FALLBACK_SEARCH_4U.run(evaluate, reg, time.perf_counter(), 1e-9, None, reg.bounds)
    assert rows == [5**4] and np.array_equal(out.u, first.u) and out.cost == first.cost


def _dense_minimum(reg, evaluate, lo, hi, n=20001):
    """Return the least cost (and its control, rad) of the synthetic problem on a dense grid, polished by bounded
    Brent around the grid's best to 1e-13 (the reference an exact search must match)."""
    from scipy.optimize import minimize_scalar

    def j(th):
        x, _ = evaluate(np.array([[th]]))
        return float(reg.cost(x, np.array([[th]]))[0])

    grid = np.linspace(lo, hi, n)
    x, _ = evaluate(grid[:, None])
    costs = reg.cost(x, grid[:, None])
    k = int(np.argmin(costs))
    step = (hi - lo) / (n - 1)
    r = minimize_scalar(j, bounds=(max(lo, grid[k] - step), min(hi, grid[k] + step)), method="bounded",
                        options={"xatol": 1e-13})
    return min((float(costs[k]), grid[k]), (float(r.fun), float(r.x)))


@pytest.mark.parametrize("case", ["one basin", "two basins", "at a bound"])
def test_the_quartic_search_finds_the_exact_minimum_of_a_model_quadratic_in_the_control(case):
    """A map quadratic in theta makes the cost a quartic: two model calls (four probe rows, then the bounds and the
    cubic's real roots) give its minimum over the box to rounding, where the dense grid's polished best is the
    reference; with two basins the better one, and a minimum past the box's edge lands on that edge."""
    from slip_core.control.nlqr import P2_SEARCH

    t1, t2 = math.radians(25.0), math.radians(45.0)
    a = {"one basin": lambda th: 3.0 * (th - t1) + 2.0 * (th - t1) ** 2,
         "two basins": lambda th: 3.0 * (th - t1) * (th - t2),
         "at a bound": lambda th: 3.0 * (th - math.radians(-10.0))}[case]
    reg, evaluate, rows = _search_problem(a)
    out = P2_SEARCH.run(evaluate, reg, 0.0, math.inf, None)
    assert rows[0] == 4 and len(rows) == 2 and rows[1] <= 5
    best_cost, best_u = _dense_minimum(reg, evaluate, *reg.bounds[0])
    assert out.cost <= best_cost + 1e-12
    assert abs(out.u[0] - best_u) < 1e-6
    if case == "at a bound":
        assert out.u[0] == reg.bounds[0, 0]


def test_the_quartic_search_hands_a_model_that_is_not_quadratic_to_the_zoom_search():
    """A cubic term fails the check point: the zoom search answers instead (its first grid follows the probe)."""
    from slip_core.control.nlqr import P2_SEARCH, SURROGATE_SEARCH

    t1 = math.radians(25.0)
    reg, evaluate, rows = _search_problem(lambda th: 3.0 * (th - t1) + 50.0 * (th - t1) ** 3)
    out = P2_SEARCH.run(evaluate, reg, 0.0, math.inf, None)
    assert rows[0] == 4 and rows[1:] == [SURROGATE_SEARCH.points[0], *SURROGATE_SEARCH.points[1:]]
    assert (out.stages, out.planned) == (3, 3) and math.isfinite(out.cost)


def _along_a_pushed_trajectory(answer, seed: int, steps: int = 60) -> None:
    """Call ``answer(x)`` at each apex of the exact map from (2.5, 1.075), pushed in (vx, z) every fifth step, and
    step with the command it returns (each one must step without a fall)."""
    rng = np.random.default_rng(seed)
    x = np.array([2.5, 1.075])
    for i in range(steps):
        if i % 5 == 4:
            x = x + rng.normal(0.0, (0.05, 0.005))
        res = step_batch(x[None, :], np.array([answer(x).control()]), PAPER_2D)
        assert res.codes[0] == 0
        x = res.apex_2d[0]


def test_nlqr_p2_solves_its_quartic_exactly_never_worse_than_the_zoom_grid(models_dir):
    """The real p2 surrogate passes the check at every apex here, and its answer costs no more (on the same model)
    than the zoom search's best candidate, along a pushed trajectory of the exact map."""
    from slip_core.control.nlqr import SURROGATE_SEARCH, QuarticSearch

    quartic = make_controller("nlqr-p2", models_dir, PAPER_2D)
    zoom = make_controller("nlqr-p2", models_dir, PAPER_2D)
    assert isinstance(quartic.search, QuarticSearch)
    zoom.search = SURROGATE_SEARCH

    def answer(x):
        a, b = quartic.solve(x), zoom.solve(x)
        assert not a.fallback and not b.fallback
        assert a.predicted_cost <= b.predicted_cost + 1e-12
        assert a.reason == "" and a.solve_time > 0
        return a

    _along_a_pushed_trajectory(answer, seed=3)


def test_nlqr_nn_runs_the_zoom_search_in_one_compiled_call_with_the_zoom_searchs_answers(models_dir):
    """nlqr-nn's search is the zoom search's stages in one compiled call: along a pushed trajectory of the exact map
    it calls the model through Python not once, and each answer is the zoom search's on the same model. Only the
    float32 activations' rounding (numba's tanhf, numpy's SIMD tanh) may differ: each predicted output by at most
    twice ``Surrogate.nn_error_bound``, each cost by what that moves a quadratic cost, and a control only where
    two candidates' costs tie to within that (a different grid point, at no higher cost)."""
    from slip_core.control.nlqr import SURROGATE_SEARCH, NetworkSearch

    compiled = make_controller("nlqr-nn", models_dir, PAPER_2D)
    zoom = make_controller("nlqr-nn", models_dir, PAPER_2D)
    assert isinstance(compiled.search, NetworkSearch)
    zoom.search = SURROGATE_SEARCH
    model, reg = compiled.model, compiled.reg
    delta = 2.0 * model.nn_error_bound()
    calls = []
    predict = compiled._predict
    compiled._predict = lambda s, u: (calls.append(len(u)), predict(s, u))[1]

    def answer(x):
        a, b = compiled.solve(x), zoom.solve(x)
        assert not a.fallback and not b.fallback and a.reason == "" and a.solve_time > 0
        e = np.abs(np.asarray(b.predicted_state) - reg.x0)
        tol = float(np.sum(reg.state_weights * (2.0 * e * delta + delta * delta)))
        assert abs(a.predicted_cost - b.predicted_cost) <= tol
        u = np.array([[a.touchdown_angle]])
        assert np.all(np.abs(np.asarray(a.predicted_state) - model.predict_controls(x, u)[0]) <= delta)
        return a

    _along_a_pushed_trajectory(answer, seed=5)
    assert calls == []


def test_the_network_search_hands_a_caller_without_the_state_to_the_zoom_search(models_dir):
    """A plain ``evaluate`` (no state to compile the search at) gets the zoom search itself: the same rows, the
    same answer."""
    from slip_core.control.nlqr import SURROGATE_SEARCH, NetworkSearch

    t1 = math.radians(25.0)
    reg, evaluate, rows = _search_problem(lambda th: 3.0 * (th - t1) + 50.0 * (th - t1) ** 3)
    network = NetworkSearch(SURROGATE_SEARCH, make_controller("nlqr-nn", models_dir, PAPER_2D).model.nn_layers())
    out = network.run(evaluate, reg, 0.0, math.inf, None)
    zoom_rows, rows[:] = list(rows), []
    ref = SURROGATE_SEARCH.run(evaluate, reg, 0.0, math.inf, None)
    assert zoom_rows == rows == list(SURROGATE_SEARCH.points)
    assert out.u[0] == ref.u[0] and out.cost == ref.cost


@pytest.mark.parametrize("seed", range(40))
def test_real_cubic_roots_are_the_polynomials_real_roots(seed):
    """Three separated real roots, or one real root and a complex pair, or a quadratic or a line: every real root
    is found and no other, each to the first-order error bound of a simple root, eps * sum_i |c_i| |r|^i / |p'(r)|
    (the rounding of evaluating p at r, and of the test's own coefficients), times a safety factor of 1000."""
    from slip_core.control.nlqr import real_cubic_roots

    rng = np.random.default_rng(seed)
    kind = seed % 4
    if kind == 0:  # three real roots at least 0.1 apart
        roots = np.sort(rng.uniform(-2, 2, 3))
        while np.min(np.diff(roots)) < 0.1:
            roots = np.sort(rng.uniform(-2, 2, 3))
        coef = rng.uniform(0.5, 3) * np.poly(roots)
    elif kind == 1:  # one real root and a complex pair
        r, re, im = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(0.1, 2)
        roots = np.array([r])
        coef = rng.uniform(-3, -0.5) * np.real(np.poly([r, re + 1j * im, re - 1j * im]))
    elif kind == 2:  # a quadratic with two real roots at least 0.1 apart
        roots = np.sort(rng.uniform(-2, 2, 2))
        while np.diff(roots)[0] < 0.1:
            roots = np.sort(rng.uniform(-2, 2, 2))
        coef = np.concatenate([[0.0], rng.uniform(0.5, 3) * np.poly(roots)])
    else:  # a line
        roots = np.array([rng.uniform(-2, 2)])
        coef = np.concatenate([[0.0, 0.0], rng.uniform(0.5, 3) * np.poly(roots)])
    found = np.sort(real_cubic_roots(*coef))
    assert found.shape == roots.shape
    powers = np.abs(roots[:, None]) ** np.arange(3, -1, -1)  # |r|^3 .. |r|^0, in coef's order
    slope = np.abs(np.polyval(np.polyder(coef), roots))  # |p'(r)|: at least a * 0.1^2 for these roots
    bound = 1000 * np.finfo(float).eps * (powers @ np.abs(coef)) / slope
    assert np.all(np.abs(found - roots) <= bound), (found - roots, bound)
    assert real_cubic_roots(0.0, 0.0, 0.0, 1.0) == [] and real_cubic_roots(0.0, 1.0, 0.0, 1.0) == []


def test_the_exact_nlqr_on_one_control_is_answered_inline_and_on_two_by_the_worker(models_dir):
    """The runtime answers a ``bounded`` controller in the apex callback: the one-control exact search (3-5 ms,
    budget-checked between its model calls) is; the two-control one (1440 pairs in its first grid) keeps the
    worker and its watchdog, and so does a stalled controller."""
    from slip_core.runtime.solve_runner import SolveRunner, TransportMargin

    def runner(name, **kw):
        ctl = make_controller(name, models_dir, PAPER_2D, **kw)
        return SolveRunner(ctl, OneStepLQR(paper_regulator(PAPER_2D)), lambda a: None, lambda s: None,
                           TransportMargin(0.005))

    assert runner("nlqr-exact").inline
    kd = runner("nlqr-exact-kd")
    assert not kd.inline and kd.submit is not None
    kd.close()
    stalled = runner("nlqr-exact", stall=0.01)
    assert not stalled.inline
    stalled.close()
