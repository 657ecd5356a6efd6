"""Step datasets: inputs (apex state, control) -> next apex or failure, from the exact map.

The paper's grid (Bhounsule et al., sec. 5) and scrambled-Sobol designs (scipy.stats.qmc) for
the richer control sets. A dataset is saved as .npz with its parameters and a content hash.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import qmc

from ..artifacts.files import atomic_write
from ..physics.maps import CONTROL_NAMES, expand_controls, step_batch
from ..physics.params import PAPER_VX, PAPER_Z, SlipParams
from ..sweeps.engine import Engine

#: The paper's grid: vx 0.5..5 by 0.5, z 0.95..1.15 by 0.025, theta 5..60 deg by 5 deg.
PAPER_THETA_DEG = np.arange(5.0, 60.0001, 5.0)


@dataclass
class Dataset:
    """Inputs, outputs and failure codes of simulated steps, with their definitions."""

    states: np.ndarray  # (N, len(state_names))
    controls: np.ndarray  # (N, len(control_names))
    next_states: np.ndarray  # (N, len(state_names)), NaN on failure
    codes: np.ndarray  # (N,) Failure codes
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    params: SlipParams
    design: str
    output_names: tuple[str, ...] = ()  # default: the state names

    def __post_init__(self) -> None:
        if not self.output_names:
            self.output_names = tuple(self.state_names)

    @property
    def success(self) -> np.ndarray:
        """Return the mask of successful steps."""
        return self.codes == 0

    def sha256(self) -> str:
        """Return the hash of the arrays and definitions (identifies the training data)."""
        h = hashlib.sha256()
        for a in (self.states, self.controls, self.next_states, self.codes):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(json.dumps([self.state_names, self.control_names, self.params.to_dict(),
                             list(self.output_names)]).encode())
        return h.hexdigest()

    def save(self, path: str) -> None:
        """Write the dataset atomically to an .npz file."""
        meta = json.dumps({"state_names": self.state_names, "control_names": self.control_names,
                           "output_names": self.output_names,
                           "params": self.params.to_dict(), "design": self.design, "sha256": self.sha256()})
        with atomic_write(path) as fh:
            np.savez(fh, states=self.states, controls=self.controls, next_states=self.next_states,
                     codes=self.codes, meta=np.array(meta))

    @classmethod
    def load(cls, path: str) -> Dataset:
        """Read a dataset written by :meth:`save` (no pickle is ever loaded)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                ds = cls(z["states"], z["controls"], z["next_states"], z["codes"],
                         tuple(meta["state_names"]), tuple(meta["control_names"]),
                         SlipParams.from_dict(meta["params"]), meta["design"],
                         tuple(meta.get("output_names", ())))
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a slip dataset ({e})") from None
        if ds.sha256() != meta["sha256"]:
            raise ValueError(f"{path}: content hash does not match its metadata (file altered?)")
        return ds


def paper_grid() -> tuple[np.ndarray, np.ndarray]:
    """Return the paper's 1080 inputs as states (N, 2) = (vx, z) and controls (N, 1) = theta (rad)."""
    rows = np.array(list(itertools.product(PAPER_VX, PAPER_Z, np.radians(PAPER_THETA_DEG))))
    return rows[:, :2], rows[:, 2:3]


def sobol_design(bounds: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Return n scrambled-Sobol points inside bounds (d, 2) (n rounded up to a power of two)."""
    m = int(math.ceil(math.log2(max(n, 2))))
    s = qmc.Sobol(d=bounds.shape[0], scramble=True, seed=seed).random_base2(m)
    return qmc.scale(s, bounds[:, 0], bounds[:, 1])


def simulate(
    states: np.ndarray,
    controls: np.ndarray,
    control_names: tuple[str, ...],
    params: SlipParams,
    design: str,
    progress: bool = True,
    chunk: int = 4096,
    engine: Engine | None = None,
) -> Dataset:
    """Return the dataset of one exact step for every row, chunks of rows on the engine's workers (progress bar)."""
    states = np.atleast_2d(np.asarray(states, dtype=float))
    controls = np.atleast_2d(np.asarray(controls, dtype=float))
    full = expand_controls(controls, control_names, params)
    n = states.shape[0]
    d = states.shape[1]
    nxt = np.full((n, d), np.nan)
    codes = np.empty(n, dtype=np.int64)
    idx = [1, 4] if d == 2 else list(range(5))
    engine = engine or Engine()

    def done(i, res):
        a, b = bounds[i]
        codes[a:b] = res[0]
        ok = res[0] == 0
        nxt[a:b][ok] = res[1][ok][:, idx]

    with engine.session():
        bounds = engine.split(n, chunk)
        engine.run(step_rows, [(states[a:b], full[a:b]) for a, b in bounds], context=params,
                   sizes=[b - a for a, b in bounds], desc=f"simulating {design}", unit="step",
                   progress=progress, on_done=done)
    names = ("vx", "z") if d == 2 else ("x", "vx", "y", "vy", "z")
    return Dataset(states, controls, nxt, codes, names, tuple(control_names), params, design)


def step_rows(params: SlipParams, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (failure codes, next apexes (N, 5)) of one exact step per row, in this (single-threaded) worker."""
    res = step_batch(states, controls, params, parallel=False)
    return res.codes, res.apex


def sprinter_dataset(params: SlipParams, n_log2: int, seed: int, progress: bool = True,
                     engine: Engine | None = None) -> Dataset:
    """Return a Sobol dataset of the 3D map around the sprinter gait, translation-invariant form.

    Inputs: apex (vx, vy, z) at x = y = 0 and controls (theta, phi, k_c, k_d); outputs: the next
    apex as (dx, vx, dy, vy, z) (in-line and lateral displacement, then the state).
    """
    from ..physics.gaits import fit_sprinter_gait

    g = fit_sprinter_gait()
    th, k = g.touchdown_angle, g.stiffness
    bounds = np.array([[g.apex_speed - 0.6, g.apex_speed + 0.6], [-0.4, 0.4],
                       [g.apex_height - 0.01, g.apex_height + 0.04],
                       [th - np.radians(3), th + np.radians(4)], [-np.radians(12), np.radians(12)],
                       [0.75 * k, 1.3 * k], [0.75 * k, 1.3 * k]])
    pts = sobol_design(bounds, 2**n_log2, seed)
    states = np.column_stack([np.zeros(len(pts)), pts[:, 0], np.zeros(len(pts)), pts[:, 1], pts[:, 2]])
    full = simulate(states, pts[:, 3:], CONTROL_NAMES, params, "sobol-3d", progress=progress, engine=engine)
    return Dataset(pts[:, :3], pts[:, 3:], full.next_states, full.codes, ("vx", "vy", "z"), CONTROL_NAMES, params,
                   "sobol-3d", ("dx", "vx", "dy", "vy", "z"))


def paper_dataset(params: SlipParams, progress: bool = True, engine: Engine | None = None) -> Dataset:
    """Return the paper's 1080-point grid dataset (paper: 164 successful steps)."""
    s, c = paper_grid()
    return simulate(s, c, ("touchdown_angle",), params, "paper-grid", progress=progress, chunk=128, engine=engine)


__all__ = ["Dataset", "paper_grid", "paper_dataset", "simulate", "sobol_design", "CONTROL_NAMES"]
