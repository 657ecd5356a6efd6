"""Every registered controller keeps the Controller contract: declared capabilities, declared state, and a probe
that leaves no trace; the keep-warm policy on a fake clock."""

import math

import numpy as np
import pytest

from slip_core.control.command import Command, Controller, controller_tree, probe
from slip_core.control.factory import CONTROLLER_NAMES, CONTROLLER_NAMES_3D, make_controller
from slip_core.physics.params import PAPER_2D, SPRINTER_3D
from slip_core.runtime.spin import WarmKeeping, announced_apex

APEXES = {"2d": [(2.5, 1.075), (2.3, 1.06), (1.0, 0.95), (math.nan, 1.0)],
          "3d": [(0.0, 8.2215, 0.0, 0.0, 0.886), (0.0, 8.30, 0.02, 0.1, 0.89), (0.0, 8.2215, 0.0, 0.0, 0.876)]}


def _registered(models_dir):
    for name in CONTROLLER_NAMES:
        yield name, "2d", make_controller(name, models_dir, PAPER_2D)
    yield "nlqr-p2 (presolve)", "2d", make_controller("nlqr-p2", models_dir, PAPER_2D, presolve=True)
    for name in CONTROLLER_NAMES_3D:
        yield name, "3d", make_controller(name, models_dir, SPRINTER_3D, model="3d")


@pytest.fixture(scope="module")
def registered(models_dir):
    return list(_registered(models_dir))


def _fingerprint(v, depth=0):
    """A comparable picture of a value: arrays by content, objects by their attributes (a few levels deep)."""
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, (bool, int, float, str, bytes, type(None))):
        return ("nan",) if isinstance(v, float) and math.isnan(v) else v
    if isinstance(v, (list, tuple)):
        return (type(v).__name__, tuple(_fingerprint(x, depth + 1) for x in v))
    if isinstance(v, dict):
        return ("dict", tuple(sorted((str(k), _fingerprint(x, depth + 1)) for k, x in v.items())))
    if callable(v) or depth > 4 or not hasattr(v, "__dict__"):
        return ("opaque", type(v).__name__)  # functions, locks, thread pools: not state a solve keeps
    return (type(v).__name__, tuple(sorted((k, _fingerprint(x, depth + 1)) for k, x in vars(v).items())))


def _undeclared(ctl):
    """Fingerprint every attribute of every controller in the tree except its declared state and its children."""
    out = {}
    for c in controller_tree(ctl):
        children = {id(x) for x in c.children()}
        for k, v in vars(c).items():
            if k not in c.state_fields and id(v) not in children:
                out[(type(c).__name__, id(c), k)] = _fingerprint(v)
    return out


def test_every_registered_controller_declares_its_capabilities(registered):
    for label, model, ctl in registered:
        assert isinstance(ctl, Controller), label
        for c in controller_tree(ctl):
            assert isinstance(c, Controller) and c.name, (label, type(c).__name__)
            assert all(isinstance(getattr(c, f), bool) for f in ("bounded", "presolves", "lane_changes")), label
            assert all(f in vars(c) or hasattr(type(c), f) for f in c.state_fields), (label, c.state_fields)
        assert ctl.presolves == ("presolve" in label), label  # only the wrapper pre-solves
        assert ctl.lane_changes == (model == "3d"), label  # every 3D controller keeps a lane; no 2D one has one
        if not ctl.lane_changes:
            with pytest.raises(NotImplementedError):
                ctl.set_lane(0.1)
        assert all(isinstance(k, str) and isinstance(v, int) for k, v in ctl.stats().items()), label


def test_a_lane_change_moves_where_a_3d_controller_steers(registered):
    for label, model, ctl in registered:
        if model != "3d":
            continue
        ctl.reset()
        x = APEXES["3d"][0]
        here = ctl.solve(x, math.inf).control()
        ctl.set_lane(0.2)
        there = ctl.solve(x, math.inf).control()
        ctl.set_lane(0.0)
        ctl.reset()
        assert here != there, label  # a lane 20 cm to the side: a different step from the same apex


def test_a_solve_changes_only_the_state_its_controller_declares(registered):
    # probe (keep-warm) saves and restores exactly the declared state: a solve that changed anything else
    # would make a probed run differ from an unprobed one, and "replays bit for bit" would be false
    for label, model, ctl in registered:
        ctl.reset()
        for x in APEXES[model]:
            before = _undeclared(ctl)
            c = ctl.solve(x, math.inf)
            assert isinstance(c, Command)
            if ctl.presolves:
                ctl.prepare(c)
            after = _undeclared(ctl)
            changed = sorted(k[0] + "." + k[2] for k in before if before[k] != after.get(k))
            assert not changed, f"{label}: a solve changed undeclared state {changed}"


def test_a_probe_leaves_every_controllers_declared_state_as_it_was(registered):
    for label, model, ctl in registered:
        ctl.reset()
        first, second = APEXES[model][0], APEXES[model][1]
        c = ctl.solve(first, math.inf)
        if ctl.presolves:
            ctl.prepare(c)
        saved = [_fingerprint({f: getattr(x, f) for f in x.state_fields}) for x in controller_tree(ctl)]
        probe(ctl, second, math.inf)
        assert saved == [_fingerprint({f: getattr(x, f) for f in x.state_fields}) for x in controller_tree(ctl)], label


def test_keep_warm_solves_at_every_hot_poll_and_warm_up_once_per_window():
    keep, once = WarmKeeping(every_poll=True), WarmKeeping(every_poll=False)
    waits = [0.1, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0]  # the executor's waits: 0 inside the busy-poll window
    assert [keep.due(t, ready=True) for t in waits] == [False, True, True, True, False, True, True]
    assert [once.due(t, ready=True) for t in waits] == [False, True, False, False, False, True, False]
    assert not WarmKeeping(every_poll=True).due(0.0, ready=False)  # inactive, or no apex seen yet: never


def test_no_warming_solve_starts_unless_it_is_expected_to_end_before_the_apex():
    keep = WarmKeeping(every_poll=True)
    keep.arm(10.0, 0.002)  # the apex is published at t = 10 s; a warming solve's p99 is 2 ms
    assert [keep.due(0.0, True, now) for now in (9.990, 9.997, 9.998, 9.9981, 10.0)] == [True, True, True, False, False]
    once = WarmKeeping(every_poll=False)
    once.arm(10.0, 0.002)
    assert not once.due(0.0, True, 9.999)  # the window opened too late for its one solve: none in this window
    assert not once.due(0.0, True, 9.990)  # and not later in the same window either
    assert once.due(0.1, True, 9.0) is False and once.due(0.0, True, 9.5)  # a new window: its solve


def test_an_announced_apex_time_is_believed_only_when_it_is_plausible():
    assert announced_apex(10.2, 10.0) == 10.2  # the next apex 0.2 s on
    assert announced_apex(9.99, 10.0) == 9.99  # just past: delivery took longer than the time left (lockstep)
    for at in (math.nan, math.inf, 9.0, 16.0):  # absent (NaN), stale (a replayed bag), or implausibly far
        assert math.isnan(announced_apex(at, 10.0))
