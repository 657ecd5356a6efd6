"""Every two-step deadbeat branch: the seeded multi-start finds verified solutions, the same whatever the task
split, and finds the other sheet of a fold where one exists; a domain sweep keeps one part per branch."""

import numpy as np
import pytest

from slip_core.control.deadbeat3d import Deadbeat3D
from slip_core.sweeps.branches import BranchSearch, box_of, design, find_branches, levenberg_marquardt, scan_chunk
from slip_core.sweeps.domain import DomainSpec, boundary_chunk, run_domain, summarise_domain
from slip_core.sweeps.engine import Engine

#: An apex 15 cm to the side of the reference: inside the local branch's domain, next to its fold.
FOLD_APEX = np.array([0.0, 0.0, 0.15, 0.0, 0.0])


@pytest.fixture(scope="module")
def engine():
    with Engine(workers=2) as e:
        yield e


def test_the_design_is_seeded_and_inside_the_box():
    db = Deadbeat3D()
    spec = BranchSearch(samples_log2=8, starts=8, seed=3)
    pb = db.problem("E1", "trajectory", 0)
    a = design(spec, pb, 0, 256)
    lo, hi = box_of(pb)
    assert np.all(a >= lo) and np.all(a <= hi)
    np.testing.assert_array_equal(design(spec, pb, 100, 110), a[100:110])  # any slice, in any worker
    assert not np.array_equal(design(BranchSearch(samples_log2=8, starts=8, seed=4), pb, 0, 10), a[:10])


def test_the_multi_start_gives_verified_solutions_whatever_the_task_split(engine):
    spec = BranchSearch(synergy="E1", samples_log2=12, starts=48, seed=0, chunk=1024)
    one = find_branches(spec, engine=engine, progress=False)
    assert one["branches"] and one["branches"][0]["local"]  # the reference schedule is among them
    assert all(b["residual"] <= 1e-10 for b in one["branches"])
    assert one["evidence"]["polished"] == 48 and 0 < one["evidence"]["feasible_share"] < 1
    # the starts polished depend on the seed only: the scan cut into other tasks ranks the same schedules
    context = (spec, Deadbeat3D().gait, Deadbeat3D().x_star)
    whole = scan_chunk(context, 0, spec.samples)
    parts = [scan_chunk(context, a, a + 256) for a in range(0, spec.samples, 256)][::-1]  # finished in reverse
    idx = np.concatenate([p[0] for p in parts])
    res = np.concatenate([p[1] for p in parts])
    np.testing.assert_array_equal(res[np.argsort(idx)], whole[1])


def test_next_to_a_fold_the_local_search_finds_the_other_sheet():
    db = Deadbeat3D()
    x0 = db.x_star + FOLD_APEX
    s = db.solve(x0, "E1", "trajectory")  # the local branch, by continuation from the reference
    assert s.ok
    spec = DomainSpec("E1", "trajectory", ("y",), ((0.15, 0.15),), (1,))
    (_, others), = boundary_chunk(spec, [(0, s.controls.ravel().tolist())])
    assert others, "no second solution next to the fold"
    pb = db.problem("E1", "trajectory", 0)
    for o in others:
        v, res, _ = levenberg_marquardt(pb, x0, pb.free_of(np.array(o)), 5, 1e-10)
        assert res <= 1e-10  # verified on the exact map
        other = db.verified(pb, x0, np.array(o).reshape(2, 4), 0, iterations=0, continuation_steps=0, residual=res,
                            t0=0.0)
        assert abs(other.apex_error[0] - s.apex_error[0]) > 1e-3  # a different correction, not the same one


def test_a_sweep_with_every_branch_keeps_one_part_per_branch_and_counts_the_overlap(engine, tmp_path):
    spec = DomainSpec("E1", "trajectory", ("y",), ((0.0, 0.2),), (9,), chunk=3, branches="all", search_log2=10,
                      search_starts=16)
    doc = run_domain(spec, str(tmp_path / "d.zarr"), engine=engine, progress=False)
    assert len(doc["branches"]) >= 2 and doc["branches"][0]["branch"] == 0
    assert doc["in_several_branches"] >= 1  # the fold's other sheet overlaps the local branch at y = 0.15 (its edge)
    from slip_core.sweeps.store import SweepStore

    store = SweepStore.read(str(tmp_path / "d.zarr"))
    assert summarise_domain(store)["branches"] == doc["branches"]
    a, b = store.array("branch-0", "schedule"), store.array("branch-1", "schedule")
    both = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0])
    assert both.any() and np.all(np.max(np.abs(a[both] - b[both]), axis=1) > 1e-6)  # own solutions, not copies
