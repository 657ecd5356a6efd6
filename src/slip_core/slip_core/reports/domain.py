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
    dist = store.array(branch_part(0), "distance").reshape(grid)  # the local branch (every branch: plot_branch_figures)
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


def _two_step_legs(db, x0: np.ndarray, schedule: np.ndarray) -> list:
    """Return the two steps' sampled trajectories from apex x0 under a (2, 4) schedule."""
    from ..physics.maps import trajectory

    legs, x = [], np.asarray(x0, dtype=float)
    for u in np.asarray(schedule).reshape(2, 4):
        tr = trajectory(x, tuple(u), db.params)
        legs.append(tr)
        x = tr.result.apex
    return legs


def plot_branch_figures(store: SweepStore, out_dir: str) -> list[str]:
    """Write Fig. 7 (every branch over the (x, y) slice, five corrections) and, where two branches overlap,
    Fig. 8(b)/(c) (two corrections of one initial apex); return the paths."""
    from ..control.deadbeat3d import Deadbeat3D
    from .plots import plot_branches_slice, plot_two_maneuvers

    spec = store.spec
    if list(spec["axes"]) != ["x", "y"]:
        return []
    grid = spec["grid"]
    parts = [branch_part(k) for k in range(len([p for p in store.parts() if p.startswith("branch-")]))]
    dist = [store.array(p, "distance").reshape(grid) for p in parts]
    sched = [store.array(p, "schedule") for p in parts]
    member = np.array([np.isfinite(d) for d in dist])
    overlap = member.sum(axis=0) > 1
    pts = [np.linspace(lo, hi, n) for (lo, hi), n in zip(spec["ranges"], grid)]
    db = Deadbeat3D()
    # five corrections on the local branch: the reference and four points spread over its distances
    flat = dist[0].ravel()
    ok = np.flatnonzero(np.isfinite(flat))
    picks = [int(ok[np.argmin(np.abs(flat[ok]))])] if ok.size else []
    if ok.size:
        order = ok[np.argsort(flat[ok])]
        picks += [int(order[int(q * (order.size - 1))]) for q in (0.35, 0.6, 0.8, 1.0)]
    trajectories = []
    for p in dict.fromkeys(picks):
        i, j = np.unravel_index(p, grid)
        x0 = db.x_star + np.array([pts[0][i], 0.0, pts[1][j], 0.0, 0.0])
        trajectories.append(_two_step_legs(db, x0, sched[0][p]))
    os.makedirs(out_dir, exist_ok=True)
    paths = [plot_branches_slice({"x": pts[0], "y": pts[1], "distances": dist, "overlap": overlap,
                                  "synergy": spec["synergy"], "trajectories": trajectories},
                                 os.path.join(out_dir, f"fig7-{spec['synergy']}-branches.png"))]
    if overlap.any():
        # the overlap point where the two corrections differ most after the first step
        both = np.flatnonzero(overlap.ravel())
        gap = np.abs(dist[1].ravel()[both] - dist[0].ravel()[both])
        p = int(both[int(np.argmax(gap))])
        i, j = np.unravel_index(p, grid)
        pert = np.array([pts[0][i], 0.0, pts[1][j], 0.0, 0.0])
        ks = sorted((k for k in range(len(parts)) if member[k].ravel()[p]), key=lambda k: dist[k].ravel()[p])[:2]
        mans = [{"branch": k, "distance": float(dist[k].ravel()[p]), "legs": _two_step_legs(db, db.x_star + pert,
                                                                                          sched[k][p]),
                 "caption": "closer to one-step correction" if n == 0 else "farther from one-step correction"}
                for n, k in enumerate(ks)]
        paths.append(plot_two_maneuvers({"maneuvers": mans, "perturbation": f"x {pert[0]:+.3f} m, y {pert[2]:+.3f} m"},
                                        os.path.join(out_dir, f"fig8-{spec['synergy']}-two-maneuvers.png")))
    return paths
