"""Fixed point, linearisation and the sprinter gait against the papers."""

import math

import numpy as np
import pytest

from slip_core.physics.gaits import fit_sprinter_gait, fixed_point_2d, linearize_2d
from slip_core.physics.maps import step


def test_fixed_point_at_20_degrees(paper):
    fp = fixed_point_2d(paper, math.radians(20), z=1.038)
    assert fp.vx == pytest.approx(2.04, abs=0.005)  # paper: (2.04, 1.038)
    assert fp.residual < 1e-10
    fp2 = fixed_point_2d(paper, math.radians(20), z=None, vx=2.04)
    assert fp2.z == pytest.approx(1.038, abs=0.001)


def test_linearization_matches_paper(paper):
    fp = fixed_point_2d(paper, math.radians(20))
    lin = linearize_2d(paper, fp.state, np.array([fp.touchdown_angle]))
    np.testing.assert_allclose(lin.A, [[2.503, -2.568], [-0.312, 1.534]], rtol=5e-3)
    np.testing.assert_allclose(lin.B[:, 0], [-11.663, 2.426], rtol=5e-3)
    ev = lin.eigenvalues
    assert ev[0] == pytest.approx(1.0, abs=1e-6)  # energy conservation
    assert ev[1] == pytest.approx(3.03, abs=0.01)


def test_sprinter_gait_reproduces_measurements():
    g = fit_sprinter_gait()
    assert g.contact_time == pytest.approx(0.110, abs=1e-9)
    assert g.flight_time == pytest.approx(0.141, abs=1e-9)
    assert g.mean_contact_speed == pytest.approx(8.1, abs=1e-9)
    r = step(g.state(), g.control(), g.params)
    np.testing.assert_allclose(r.apex[1:], g.state()[1:], atol=1e-9)  # period one, no lateral motion


def test_cli_main_runs_twice_in_one_process(capsys):
    """The verbs are registered per parser, not into a module-level list: a second main() works."""
    from slip_core.cli import main

    assert main(["fixed-point", "--json"]) == 0
    assert main(["fixed-point", "--json"]) == 0
    assert main(["train", "--models", "bogus"]) == 2  # the extra verbs are there, and a bad name is one line
    err = capsys.readouterr().err
    assert "unknown model(s) ['bogus']" in err and "Traceback" not in err


@pytest.mark.parametrize("argv,needle", [
    (["demo", "--steps", "-5"], "--steps -5: expected a number in [0, 1e+07]"),
    (["demo", "--initial-vx", "nan"], "--initial-vx nan"),
    (["demo", "--initial-z", "-1"], "--initial-z -1.0: expected a number in [0.001, 5]"),
    (["demo", "--real-time-factor", "0"], "--real-time-factor 0.0"),
    (["deadbeat", "--perturb", "vy=1e308"], "|vy| must be at most 3"),
    (["demo", "--sim-param", "min_budget=abc"], "slip_sim: min_budget='abc': expected a finite number"),
    (["demo", "--sim-param", "on_fall=explode"], "expected one of stop, reset"),
    (["demo", "--controller-param", "controller=bogus"], "slip_controller: controller='bogus': expected one of"),
    (["demo", "--sim-param", "no_such=1"], "slip_sim: unknown parameter 'no_such'"),
])
def test_cli_refuses_meaningless_values_before_starting_anything(argv, needle, capsys):
    """One line naming the option and its bound, exit 2, no process started, no traceback."""
    from slip_core.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
