"""The engine's step map against the exact map on the paper's 1080-point grid, by foot mass and contact stiffness.

For every engine setting (foot mass share, contact time constant, engine step) each grid input is
stepped once by the MuJoCo hopper and once by the exact map.  Reported per setting: how often the two
classify a step alike (success, or the same failure), which exact successes the engine fails and why,
and the apex error where both succeed (|dvx| in m/s, |dz| in m).  As the foot gets lighter and the
contact stiffer the engine converges to the map; the table says how fast, and the plot draws it.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..learning.datasets import paper_grid
from ..physics.engine import EngineSettings
from ..physics.failures import Failure
from ..physics.maps import expand_controls, step_batch
from ..physics.params import PAPER_2D, SlipParams
from ..physics.plant import engine_hopper
from ..sweeps.engine import Engine, parallel_map

#: Friction high enough never to be the limit: the exact map's foot is pinned (infinite friction), so the
#: convergence settings lift it; the default hopper (mu = 0.8) is compared as it is.
NO_SLIP_MU = 10.0
#: The default comparison: the default hopper, then towards the map: no slip, lighter feet, stiffer contacts.
DEFAULT_SETTINGS = (
    EngineSettings(),
    EngineSettings(mu=NO_SLIP_MU),
    EngineSettings(mu=NO_SLIP_MU, foot_mass=0.01),
    EngineSettings(mu=NO_SLIP_MU, foot_mass=0.001),
    EngineSettings(mu=NO_SLIP_MU, foot_mass=0.001, contact=0.0005, dt=5e-5),
    EngineSettings(mu=NO_SLIP_MU, foot_mass=1e-4, contact=0.0002, dt=2e-5),
)


@dataclass(frozen=True)
class _Rows:
    """One task: grid rows under one engine setting."""

    settings: EngineSettings
    params: SlipParams
    states: np.ndarray  # (n, 2) = (vx, z)
    controls: np.ndarray  # (n, 4)


def _engine_rows(task: _Rows) -> tuple[np.ndarray, np.ndarray]:
    """Return (failure codes, next apexes (n, 5)) of the engine for a task's rows, in this worker."""
    hopper = engine_hopper(task.params, task.settings)
    codes = np.empty(len(task.states), dtype=np.int64)
    apex = np.full((len(task.states), 5), np.nan)
    for i, ((vx, z), u) in enumerate(zip(task.states, task.controls)):
        r = hopper.step([0.0, vx, 0.0, 0.0, z], u)
        codes[i] = int(r.failure)
        apex[i] = r.apex
    return codes, apex


def compare_on_grid(settings: tuple[EngineSettings, ...] = DEFAULT_SETTINGS, params: SlipParams = PAPER_2D,
                    engine: Engine | None = None, progress: bool = True, rows_per_task: int = 60) -> dict:
    """Return, per engine setting, the classification agreement and the apex error (m/s, m) against the exact map."""
    states, theta = paper_grid()
    controls = expand_controls(theta, ("touchdown_angle",), params)
    exact = step_batch(states, controls, params)
    tasks = [_Rows(s, params, states[a:a + rows_per_task], controls[a:a + rows_per_task])
             for s in settings for a in range(0, len(states), rows_per_task)]
    t0 = time.perf_counter()
    parts = parallel_map(_engine_rows, tasks, desc="engine steps", unit="task", progress=progress, engine=engine)
    seconds = time.perf_counter() - t0
    per = len(range(0, len(states), rows_per_task))
    rows = []
    for j, s in enumerate(settings):
        codes = np.concatenate([c for c, _ in parts[j * per:(j + 1) * per]])
        apex = np.vstack([a for _, a in parts[j * per:(j + 1) * per]])
        rows.append(_summary(s, codes, apex, exact.codes, exact.apex))
    return {"grid": "paper 1080 (vx 0.5..5 m/s, z 0.95..1.15 m, theta 5..60 deg)", "params": params.to_dict(),
            "exact_successes": int(exact.success.sum()), "settings": rows, "seconds": seconds,
            "engine_steps_per_second": len(tasks) * rows_per_task / seconds if seconds > 0 else float("nan")}


def _summary(s: EngineSettings, codes: np.ndarray, apex: np.ndarray, exact_codes: np.ndarray,
             exact_apex: np.ndarray) -> dict:
    """Return one setting's row: agreement, the exact successes it fails (by failure) and the apex errors."""
    both = (codes == 0) & (exact_codes == 0)
    dvx = np.abs(apex[both, 1] - exact_apex[both, 1])
    dz = np.abs(apex[both, 4] - exact_apex[both, 4])
    lost = Counter(Failure(int(c)).name for c, e in zip(codes, exact_codes) if e == 0 and c != 0)
    gained = Counter(Failure(int(e)).name for c, e in zip(codes, exact_codes) if e != 0 and c == 0)
    other = Counter(f"{Failure(int(e)).name} -> {Failure(int(c)).name}" for c, e in zip(codes, exact_codes)
                    if e != 0 and c != 0 and c != e)
    return {"settings": s.to_dict(), "successes": int((codes == 0).sum()),
            "same_class": int((codes == exact_codes).sum()),
            "same_success": int(((codes == 0) == (exact_codes == 0)).sum()),
            "exact_successes_failed": dict(lost), "exact_failures_succeeded": dict(gained),
            "other_failure": dict(other),
            "both_succeed": int(both.sum()),
            "dvx_ms": {"median": _q(dvx, 50), "p90": _q(dvx, 90), "max": _q(dvx, 100)},
            "dz_m": {"median": _q(dz, 50), "p90": _q(dz, 90), "max": _q(dz, 100)}}


def _q(a: np.ndarray, q: float) -> float:
    """Return the q-th percentile of a (NaN when a is empty)."""
    return float(np.percentile(a, q)) if a.size else float("nan")
