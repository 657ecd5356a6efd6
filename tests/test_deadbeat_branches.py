"""The 3D law's other branches in the run-time controller: the stored table, the trainer, the controller, the CLI.

Carver et al. find a second solution branch of the two-step law (their Fig. 7 and 8). At our sprinter gait
the path law (E1s) has three solutions at the reference apex: the reference schedule, a shorter step that
lands on the same apex, and a high hop. Where the local branch has no two-step solution (a lower apex,
a larger lateral offset or speed) the hop's branch often has one, so ``deadbeat-branches`` corrects pushes
that ``deadbeat`` can only hand to its NLQR. All of it runs on the committed models and the exact map.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from slip_core.artifacts.laws import BRANCH_BOX, load_branch_table_3d
from slip_core.artifacts.manifest import ModelFileError
from slip_core.control.deadbeat3d import CRITERIA, Deadbeat3D, DeadbeatController3D
from slip_core.control.factory import make_controller
from slip_core.learning.laws import BRANCH_SOLVED_TOL, DISTINCT, _continue_branches
from slip_core.physics.params import SPRINTER_3D
from slip_core.reports.branch_pushes import CORRECTED_TOL, VARIANTS, two_steps

#: An apex 7 cm off the lane: the local branch has no two-step law there (the law ends near 5 cm), neither
#: from the law's nearest point nor by the full continuation from the reference.
WIDE_APEX = (0.0, 0.0, 0.07, 0.0, 0.0)


@pytest.fixture(scope="module")
def db():
    return Deadbeat3D()


@pytest.fixture(scope="module")
def table(models_dir):
    return load_branch_table_3d(models_dir)


def _apex(db, delta):
    return db.x_star + np.asarray(delta, dtype=float)


def _path_error(db, x0, schedule):
    apex, ok = db.rollout(x0, np.asarray(schedule, dtype=float)[None])
    return float(np.linalg.norm((apex[0, -1] - db.reference(2))[list(CRITERIA["path"])])) if ok[0] else math.inf


def test_every_stored_solution_corrects_its_apex_in_two_steps_and_is_not_the_local_one(db, table):
    assert len(table.branches) >= 1 and set(table.branches) <= set(range(1, 64))
    rng = np.random.default_rng(0)
    for i in rng.choice(len(table.deltas), size=min(24, len(table.deltas)), replace=False):
        x0 = db.x_star.copy()
        x0[1:] += table.deltas[i]
        assert _path_error(db, x0, table.schedules[i]) <= BRANCH_SOLVED_TOL
        pb = db.problem("E1s", "path")
        jac = pb.residual_jac(x0, pb.free_of(table.schedules[i]))[1]
        # the same finite differences at the same point: equal up to rounding amplified by 1 / FD step
        assert np.linalg.norm(table.jacobians[i] - jac) <= 1e-6 * np.linalg.norm(jac)
        local = db.solve(x0, "E1s", "path")
        if local.ok:  # where the local branch solves too, the stored solution is another one
            assert np.max(np.abs(local.controls / db.scale - table.schedules[i] / db.scale)) >= DISTINCT
    assert np.all(table.deltas >= BRANCH_BOX[:, 0]) and np.all(table.deltas <= BRANCH_BOX[:, 1])


def test_where_the_local_branch_has_no_law_another_branch_corrects_the_push(models_dir, db):
    x0 = _apex(db, WIDE_APEX)
    assert not db.solve(x0, "E1s", "path").ok  # no local two-step law, even by the full continuation
    local = DeadbeatController3D.from_dir(models_dir, **VARIANTS["local"])
    err, paths, _ = two_steps(local, db, x0)
    assert err > 1e-3 and paths == ["reference", "reference"]  # no deadbeat law: the gait's control
    every = DeadbeatController3D.from_dir(models_dir, **VARIANTS["all branches"])
    err, paths, _ = two_steps(every, db, x0)
    assert err <= CORRECTED_TOL
    assert paths[0].startswith("branch-") and paths[1] == "plan"  # step 2 is the schedule's, no solve
    assert every.stats()[f"answered_by_{paths[0]}"] == 1 and every.stats()["answered_by_plan"] == 1


def test_the_branches_controller_answers_like_the_local_one_where_the_law_holds(models_dir, db):
    x0 = _apex(db, (0.0, 0.1, 0.01, -0.1, 0.004))
    a = DeadbeatController3D.from_dir(models_dir, **VARIANTS["local"])
    b = DeadbeatController3D.from_dir(models_dir, **VARIANTS["all branches"])
    ca, cb = a.solve(x0), b.solve(x0)
    assert a.stats() == b.stats() == {"answered_by_law": 1}
    assert np.array_equal(ca.control(), cb.control())


def test_the_factory_builds_it_with_its_nlqr_and_it_never_raises(models_dir, db):
    ctl = make_controller("deadbeat-branches", models_dir, SPRINTER_3D, model="3d")
    assert ctl.name == "deadbeat-branches" and ctl.children()
    for bad in ([np.nan] * 5, [1.0, 2.0], _apex(db, (0, 3.0, 0.5, 2.0, 0.3))):
        c = ctl.solve(bad, 0.014)
        assert len(c.control()) == 4 and np.all(np.isfinite(c.control()))


def test_a_tampered_branch_table_is_refused_in_one_line(models_dir, tmp_path):
    d = tmp_path / "models"
    shutil.copytree(models_dir, d)
    path = d / "deadbeat-3d-branches.npz"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ModelFileError) as e:
        load_branch_table_3d(str(d))
    assert "deadbeat-3d-branches" in str(e.value) and "\n" not in str(e.value)


def test_the_trainer_keeps_only_verified_solutions_of_other_branches(db, table, models_dir):
    with open(os.path.join(models_dir, "manifest.json")) as fh:
        entry = json.load(fh)["models"]["deadbeat-3d-branches"]
    assert entry["solutions_at_reference"] == 1 + len(entry["branches"])
    header = json.loads(str(np.load(os.path.join(models_dir, entry["file"]))["header"]))
    seeds = [(b["branch"], b["seed_schedule"]) for b in header["branches"]]
    deltas = np.array([[0.0, 0.07, 0.0, 0.0], [0.1, 0.02, 0.1, 0.005], [-0.3, -0.08, 0.4, 0.0]])
    rows = _continue_branches(("E1s", 0, deltas, seeds))
    assert any(r[0] == 0 for r in rows)  # the apex off the lane: the hop's branch reaches it
    for i, k, sch, first, jac in rows:
        assert k in dict(seeds) and _path_error(db, _apex(db, (0, *deltas[i])), np.reshape(sch, (2, 4))) \
            <= BRANCH_SOLVED_TOL
        assert first > 0.0 and len(jac) == 16 and np.all(np.isfinite(jac))  # 4 targets x 4 free controls


def test_slip_deadbeat_pushes_counts_local_against_all_branches(models_dir, tmp_path):
    r = subprocess.run([sys.executable, "-m", "slip_core", "deadbeat-pushes", "--pushes", "12", "--seed", "3",
                        "--models-dir", models_dir, "--plot", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    c = d["controllers"]
    assert set(c) == set(VARIANTS) and d["pushes"] == 12
    assert c["all branches"]["corrected"] == c["local"]["corrected"] + d["only_with_all_branches"] \
        - d["lost_with_all_branches"]
    assert d["lost_with_all_branches"] == 0  # the other branches are tried only after the local one fails
    assert sum(c["local"]["first_step_answered_by"].values()) == 12
    assert sum(c["all branches"]["corrected_mask"]) == c["all branches"]["corrected"]
    with open(d["png"], "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([sys.executable, "-m", "slip_core", "deadbeat-pushes", "--pushes", "0"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "--pushes 0" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
