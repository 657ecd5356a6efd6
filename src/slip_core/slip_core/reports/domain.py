"""Where the 3D two-step deadbeat law exists: maps over initial perturbations, and their PNG slices."""

from __future__ import annotations

import itertools
import os

import numpy as np

from ..sweeps.domain import DomainSpec, branch_part, reference_chunk
from ..sweeps.engine import Engine
from ..sweeps.store import SweepStore

#: Axis labels of the perturbed apex components.
AXIS_LABELS = {"x": "initial in-line perturbation x (m)", "y": "initial lateral perturbation y (m)",
               "vx": "initial in-line speed perturbation vx (m/s)", "vy": "initial lateral speed perturbation vy (m/s)",
               "z": "initial apex height perturbation z (m)"}


def domain_map(synergy: str, criteria: str, x_range, y_range, n: int, progress: bool = True,
               workers: int | None = None, engine: Engine | None = None) -> dict:
    """Return {x, y (m), distance (n, n)}: NaN where no law exists, else the 2-norm after the first step.

    Each point is continued along the straight segment from the reference (wave 0 of ``slip sweep domain``).
    """
    spec = DomainSpec(synergy, criteria, ("x", "y"), (tuple(x_range), tuple(y_range)), (n, n), chunk=n)
    dist = np.full(spec.n_points, np.nan)

    def done(i, values):
        dist[i * spec.chunk:(i + 1) * spec.chunk] = values["distance"]

    n_tasks = -(-spec.n_points // spec.chunk)
    (engine or Engine(workers=workers)).run(reference_chunk, [(i,) for i in range(n_tasks)], context=spec,
                                            sizes=[spec.chunk] * n_tasks, desc=f"domain {synergy}", unit="point",
                                            progress=progress, on_done=done)
    xs, ys = spec.axis_points()
    return {"x": xs, "y": ys, "distance": dist.reshape(n, n), "synergy": synergy}


def plot_domain_slices(store: SweepStore, out_dir: str) -> list[str]:
    """Write one PNG per pair of axes, the other axes at their grid point nearest the reference; return the paths."""
    from .plots import plot_domain

    spec = store.spec
    axes, grid = spec["axes"], spec["grid"]
    pts = [np.linspace(lo, hi, n) for (lo, hi), n in zip(spec["ranges"], grid)]
    dist = store.array(branch_part(0), "distance").reshape(grid)  # the local branch (Fig. 7: plot_fig7)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for a, b in itertools.combinations(range(len(axes)), 2):
        index = tuple(slice(None) if k in (a, b) else int(np.argmin(np.abs(pts[k]))) for k in range(len(axes)))
        d = dist[index]
        others = ", ".join(f"{axes[k]} = {pts[k][index[k]]:+.3g}" for k in range(len(axes)) if k not in (a, b))
        res = {"x": pts[a], "y": pts[b], "distance": d, "synergy": spec["synergy"],
               "x_label": AXIS_LABELS[axes[a]], "y_label": AXIS_LABELS[axes[b]],
               "note": f"{int(np.isfinite(d).sum())}/{d.size} points" + (f"; {others}" if others else "")}
        paths.append(plot_domain(res, os.path.join(out_dir, f"domain-{spec['synergy']}-{axes[a]}-{axes[b]}.png")))
    return paths
