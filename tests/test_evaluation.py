"""`slip eval` reproduces Bhounsule et al.'s table within the stated margins."""

import json
import subprocess
import sys

import pytest


@pytest.fixture(scope="module")
def table():
    names = "dlqr,nlqr-p2,nlqr-gp,nlqr-nn,nlqr-exact,deadbeat,nlqr-nn-kd,dlqr-dare"
    r = subprocess.run([sys.executable, "-m", "slip_core", "eval", "--controllers", names, "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("name,paper,margin", [("dlqr", 48.89, 5), ("nlqr-exact", 96.67, 5),
                                               ("nlqr-p2", 91.11, 10), ("nlqr-gp", 82.22, 10),
                                               ("nlqr-nn", 93.0, 10)])
def test_stabilised_share_near_paper(table, name, paper, margin):
    assert abs(table[name]["stabilized_pct"] - paper) <= margin


def test_exact_nlqr_reaches_the_ceiling(table):
    assert table["nlqr-exact"]["stabilized_pct"] == pytest.approx(100 * 88 / 90)


def test_stiffness_control_stabilises_and_converges(table):
    for name in ("deadbeat", "nlqr-nn-kd"):
        assert table[name]["stabilized_pct"] >= 100 * 87 / 90
        assert table[name]["converged_pct"] >= 100 * 86 / 90
    assert table["deadbeat"]["converged_within_2_steps_pct"] >= 90.0


def test_deadbeat_is_at_least_as_good_as_the_best_search(table):
    """Outside its law the deadbeat falls back to a search checked on the exact map: it loses no
    condition that the exact-map NLQR keeps (88 of 90 is the ceiling)."""
    assert table["deadbeat"]["stabilized_pct"] >= table["nlqr-exact"]["stabilized_pct"]


def test_theta_only_control_cannot_reach_the_fixed_point_energy(table):
    """Energy is conserved with theta alone, so almost no condition converges to x* itself."""
    assert table["nlqr-exact"]["converged_pct"] < 5.0


def test_riccati_lqr_is_no_better_than_the_papers_one_step_lqr(table):
    """The energy mode is uncontrollable with theta alone: the infinite-horizon gain cannot help there."""
    assert table["dlqr-dare"]["stabilized_pct"] <= table["dlqr"]["stabilized_pct"] + 100 * 2 / 90
    assert table["dlqr-dare"]["converged_pct"] < 5.0


def test_json_keys(table):
    for v in table.values():
        for k in ("stabilized_pct", "converged_pct", "solve_p50_ms", "solve_p99_ms"):
            assert k in v
