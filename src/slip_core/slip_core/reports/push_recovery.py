"""The 3D deadbeat's two-step push recovery on other plants: the schedule solved on the exact map, run on each plant.

For each lateral push (a change of the apex's vy, m/s) the two-step schedule is solved on the exact map
(Carver et al.), then both of its steps are run on the exact map and on each plant (the MuJoCo hopper at
a few settings).  Reported: the 2-norm of the apex error after the two steps (over all five components,
against the reference two steps on); as the scale, the error of the uncorrected gait (the reference
control twice) from the pushed apex; and the plant's own bias, the same from the unpushed apex (the
reference gait is the exact map's fixed point, not the engine's).  A failed step says which failure.
"""

from __future__ import annotations

import numpy as np

from ..control.deadbeat3d import Deadbeat3D
from ..physics.plant import Plant

#: Lateral pushes (m/s) of the default table.
DEFAULT_PUSHES = (0.05, 0.1, 0.2, 0.3)
#: The plants of the default table: the default engine hopper, without slipping, and with a 1 % foot.
DEFAULT_PLANTS = {"engine": "engine=mujoco", "engine, no slip": "engine=mujoco,mu=10",
                  "engine, no slip, 1 % foot": "engine=mujoco,mu=10,foot_mass=0.01"}


def _two_steps(plant: Plant, db: Deadbeat3D, x0: np.ndarray, schedule: np.ndarray) -> tuple[float | None, str]:
    """Return (2-norm apex error after the schedule's steps on the plant, failure name or '')."""
    x = x0.copy()
    for k, u in enumerate(schedule):
        r = plant.step(x, tuple(u), db.params, k)
        if not r.success:
            return None, f"step {k + 1}: {r.failure.name}"
        x = r.apex
    return float(np.linalg.norm(x - db.reference(len(schedule)))), ""


def push_recovery(pushes: tuple[float, ...] = DEFAULT_PUSHES, plants: dict[str, str] | None = None,
                  synergy: str = "E1") -> dict:
    """Return, per lateral push (m/s), the apex error (m, m/s 2-norm) after two deadbeat steps on each plant."""
    plants = dict(DEFAULT_PLANTS if plants is None else plants)
    parsed = {"exact": Plant(), **{label: Plant.parse(opts) for label, opts in plants.items()}}
    db = Deadbeat3D()
    gait = np.tile(db.u_star, (2, 1))
    bias = {label: _two_steps(plant, db, db.x_star.copy(), gait) for label, plant in parsed.items()}
    rows = []
    for dvy in pushes:
        x0 = db.x_star.copy()
        x0[3] += float(dvy)
        s = db.solve(x0, synergy, "trajectory")
        row: dict = {"push_vy": float(dvy), "solved": s.ok, "reason": s.reason if not s.ok else ""}
        if s.ok:
            for label, plant in parsed.items():
                err, why = _two_steps(plant, db, x0, s.controls)
                ref, ref_why = _two_steps(plant, db, x0, np.tile(db.u_star, (len(s.controls), 1)))
                row[label] = {"error": err, "failure": why, "uncorrected_error": ref, "uncorrected_failure": ref_why}
        rows.append(row)
    return {"synergy": synergy, "criteria": "trajectory", "plants": {"exact": "", **plants},
            "reference_apex": db.x_star.tolist(), "rows": rows,
            "unpushed_gait_error": {label: {"error": e, "failure": w} for label, (e, w) in bias.items()}}
