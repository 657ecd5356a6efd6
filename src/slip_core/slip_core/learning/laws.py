"""Offline tabulation of the deadbeat laws: the 2D table on a grid, the 3D first-step policy fitted by a cubic,
and the 3D law's other branches (found by multi-start, continued over a box, stored as solutions)."""

from __future__ import annotations

import json
import os
import time

import numpy as np
from sklearn.linear_model import LinearRegression
from sklearn.preprocessing import PolynomialFeatures

from ..artifacts.files import atomic_write, file_sha256
from ..artifacts.laws import (
    BRANCH_BOX,
    BRANCHES_FORMAT_3D,
    BRANCHES_KIND_3D,
    BRANCHES_NAME_3D,
    LAW_BOX,
    LAW_DEGREE,
    LAW_FORMAT,
    LAW_FORMAT_3D,
    LAW_INPUTS,
    LAW_KIND_2D,
    LAW_KIND_3D,
    LAW_NAME_2D,
    LAW_NAME_3D,
)
from ..artifacts.manifest import update_manifest
from ..control.deadbeat2d import STIFFNESS_BOUNDS, THETA_BOUNDS, Deadbeat2D
from ..control.deadbeat3d import Deadbeat3D
from ..numerics.newton import NEWTON_TOL
from ..physics.maps import CONTROL_NAMES
from ..physics.params import PAPER_2D, SlipParams
from ..sweeps.branches import BranchSearch, find_branches
from ..sweeps.engine import Engine, parallel_map
from .datasets import sobol_design

#: The 2D law's grid of apex states (vx m/s, z m).
GRID_VX = np.round(np.arange(0.25, 5.5001, 0.125), 10)
GRID_Z = np.round(np.arange(0.90, 1.20001, 0.0125), 10)


def _solve_row(args) -> np.ndarray:
    vx, zs, params, par = args
    db = Deadbeat2D(params, parameterisation=par)
    out = np.full((len(zs), 4), np.nan)
    for j, z in enumerate(zs):
        r = db.solve(np.array([vx, z]))
        if r.ok:
            out[j] = r.control
    return out


def tabulate_law_2d(params: SlipParams = PAPER_2D, parameterisation: str = "synergy", progress: bool = True,
                    workers: int | None = None,
                    engine: Engine | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (vx grid, z grid, controls (n_vx, n_z, 4) in rad and N/m) of the law, NaN where no law exists."""
    jobs = [(vx, GRID_Z, params, parameterisation) for vx in GRID_VX]
    rows = parallel_map(_solve_row, jobs, desc="deadbeat law", unit="row", progress=progress, workers=workers,
                        engine=engine)
    return GRID_VX.copy(), GRID_Z.copy(), np.stack(rows)


def train_deadbeat_law(models_dir: str, model: str = "2d", progress: bool = True, engine: Engine | None = None) -> dict:
    """Tabulate the deadbeat law, write it to models_dir and the manifest; return its entry."""
    if model == "3d":
        return train_deadbeat_law_3d(models_dir, progress=progress, engine=engine)
    if model != "2d":
        raise ValueError(f"model must be 2d or 3d, got {model!r}")
    params = PAPER_2D
    db = Deadbeat2D(params)
    t0 = time.perf_counter()
    gvx, gz, table = tabulate_law_2d(params, progress=progress, engine=engine)
    header = {"format": LAW_FORMAT, "kind": LAW_KIND_2D, "model": "2d", "params": params.to_dict(),
              "x_star": db.x_star.tolist(), "theta_star": db.theta_star, "parameterisation": "synergy",
              "state_names": ["vx", "z"], "stiffness_bounds": list(STIFFNESS_BOUNDS),
              "theta_bounds": list(THETA_BOUNDS), "newton_tol": NEWTON_TOL}
    fname = f"{LAW_NAME_2D}.npz"
    path = os.path.join(models_dir, fname)
    with atomic_write(path) as fh:
        np.savez(fh, header=np.array(json.dumps(header, sort_keys=True)), grid_vx=gvx, grid_z=gz, controls=table)
    solved = int(np.isfinite(table[..., 0]).sum())
    entry = {"file": fname, "sha256": file_sha256(path), "kind": LAW_KIND_2D, "model": "2d",
             "params": params.to_dict(), "state_names": ["vx", "z"],
             "domain": [[float(gvx[0]), float(gvx[-1])], [float(gz[0]), float(gz[-1])]],
             "grid": [len(gvx), len(gz)], "n_solved": solved, "n_points": int(table[..., 0].size),
             "x_star": db.x_star.tolist(), "parameterisation": "synergy k_c + k_d = 2 k*",
             "stiffness_bounds": list(STIFFNESS_BOUNDS), "fit_seconds": round(time.perf_counter() - t0, 2),
             "bytes": os.path.getsize(path)}
    update_manifest(models_dir, {LAW_NAME_2D: entry}, {}, seed=0)
    return {"name": LAW_NAME_2D, **entry}


def _solve_samples(args):
    synergy, deltas = args
    db = Deadbeat3D()
    out = np.full((len(deltas), 8), np.nan)
    for i, d in enumerate(deltas):
        x0 = db.x_star.copy()
        x0[[1, 2, 3, 4]] += d
        s = db.solve(x0, synergy, "path")
        if s.ok and s.apex_error[-1] < 1e-6:
            out[i] = s.controls.ravel()  # both steps: step 2 warm-starts the run-time Newton polish
    return out


def train_deadbeat_law_3d(models_dir: str, synergy: str = "E1s", n_log2: int = 10, seed: int = 0,
                          progress: bool = True, engine: Engine | None = None) -> dict:
    """Sample the first-step policy over LAW_BOX, fit a cubic per control, write it; return its manifest entry."""
    t0 = time.perf_counter()
    deltas = sobol_design(LAW_BOX, 2**n_log2, seed)
    chunks = np.array_split(deltas, 32)
    rows = parallel_map(_solve_samples, [(synergy, c) for c in chunks], desc=f"deadbeat 3d law ({synergy}, path)",
                        unit="chunk", progress=progress, engine=engine)
    u = np.vstack(rows)
    ok = np.all(np.isfinite(u), axis=1)
    if ok.sum() < 100:
        raise ValueError(f"only {int(ok.sum())} of {len(u)} samples admit a deadbeat law; box too large")
    db = Deadbeat3D()
    scale = np.tile(db.scale, 2)
    u_ref = np.tile(db.u_star, 2)
    z = deltas[ok] / (LAW_BOX[:, 1] - LAW_BOX[:, 0])
    y = (u[ok] - u_ref) / scale
    feats = PolynomialFeatures(LAW_DEGREE, include_bias=True)
    phi = feats.fit_transform(z)
    lr = LinearRegression(fit_intercept=False).fit(phi, y)
    pred = lr.predict(phi) * scale + u_ref
    fit_err = np.max(np.abs(pred - u[ok]), axis=0)[:4]
    header = {"format": LAW_FORMAT_3D, "kind": LAW_KIND_3D, "model": "3d", "synergy": synergy,
              "criteria": "path", "inputs": list(LAW_INPUTS), "box": LAW_BOX.tolist(), "degree": LAW_DEGREE,
              "params": db.params.to_dict(), "x_star": db.x_star.tolist(), "u_star": db.u_star.tolist()}
    fname = f"{LAW_NAME_3D}.npz"
    path = os.path.join(models_dir, fname)
    with atomic_write(path) as fh:
        np.savez(fh, header=np.array(json.dumps(header, sort_keys=True)), powers=feats.powers_.astype(float),
                 coef=np.ascontiguousarray(lr.coef_.T), scale=scale, u_star=u_ref, span=LAW_BOX[:, 1] - LAW_BOX[:, 0])
    entry = {"file": fname, "sha256": file_sha256(path), "kind": LAW_KIND_3D, "model": "3d",
             "params": db.params.to_dict(), "synergy": synergy, "criteria": "path",
             "inputs": list(LAW_INPUTS), "domain": LAW_BOX.tolist(), "n_samples": int(len(u)),
             "n_solved": int(ok.sum()), "degree": LAW_DEGREE,
             "fit_max_abs_error": dict(zip(CONTROL_NAMES, fit_err.tolist())),
             "fit_seconds": round(time.perf_counter() - t0, 2), "bytes": os.path.getsize(path)}
    update_manifest(models_dir, {LAW_NAME_3D: entry}, {}, seed=seed)
    return {"name": LAW_NAME_3D, "n_points": int(len(u)), **entry}


#: A stored branch solution corrects its apex to this 2-norm after two steps (path components), and two
#: solutions whose scaled controls (rad, k/k*) differ by less than DISTINCT are one.
BRANCH_SOLVED_TOL = 1e-8
DISTINCT = 1e-6


def _continue_branches(args) -> list[tuple[int, int, list[float], float, list[float]]]:
    """Return (sample, branch, schedule (8,), 2-norm after step 1, Jacobian) per solution of another branch.

    Each sample apex is solved by continuation from the reference on the local branch and from each
    branch's seed; a solution that is the local one, or an earlier branch's, at that apex is not kept.
    The Jacobian is the residual's in the scaled free controls at the solution (flattened), for the
    run-time chord method. Runs in a worker.
    """
    synergy, start, deltas, seeds = args
    db = Deadbeat3D()
    pb = db.problem(synergy, "path")
    out = []
    for i, d in enumerate(deltas):
        x0 = db.x_star.copy()
        x0[[1, 2, 3, 4]] += d
        local = db.solve(x0, synergy, "path")
        known = [local.controls / db.scale] if local.ok else []
        for k, seed in seeds:
            s = db.solve(x0, synergy, "path", start=(db.x_star, np.asarray(seed)))
            if not s.ok or s.apex_error[-1] > BRANCH_SOLVED_TOL:
                continue
            scaled = s.controls / db.scale
            if any(np.max(np.abs(scaled - other)) < DISTINCT for other in known):
                continue
            known.append(scaled)
            jac = pb.residual_jac(x0, pb.free_of(s.controls))[1]
            if jac is not None:
                out.append((start + i, k, s.controls.ravel().tolist(), float(s.apex_error[0]), jac.ravel().tolist()))
    return out


def train_branch_table_3d(models_dir: str, synergy: str = "E1s", n_log2: int = 10, seed: int = 0,
                          search_log2: int = 15, starts: int = 128, progress: bool = True,
                          engine: Engine | None = None) -> dict:
    """Find the 3D path law's branches at the reference, store each one's solutions over BRANCH_BOX; return its entry.

    The multi-start (``sweeps.branches``) finds every two-step solution at the reference apex. Each one
    that is not the reference schedule seeds a branch, continued from the reference to 2**n_log2 Sobol
    apexes of BRANCH_BOX. Stored: every apex where a branch reaches a solution that is neither the local
    branch's there nor an earlier branch's, verified on the exact map (BRANCH_SOLVED_TOL).
    """
    t0 = time.perf_counter()
    engine = engine or Engine()
    found = find_branches(BranchSearch(synergy=synergy, criteria="path", samples_log2=search_log2, starts=starts,
                                       seed=seed), engine=engine, progress=progress)
    others = [b for b in found["branches"] if not b["local"]]
    seeds = [(k + 1, b["schedule"]) for k, b in enumerate(others)]
    deltas = sobol_design(BRANCH_BOX, 2**n_log2, seed)
    cuts = np.array_split(np.arange(len(deltas)), 32)
    rows = parallel_map(_continue_branches, [(synergy, int(c[0]), deltas[c], seeds) for c in cuts if c.size],
                        desc=f"deadbeat 3d branches ({synergy}, path)", unit="chunk", progress=progress,
                        engine=engine) if seeds else []
    rows = sorted((r for chunk in rows for r in chunk), key=lambda r: (r[0], r[1]))
    db = Deadbeat3D()
    idx = np.array([r[0] for r in rows], dtype=np.int64)
    branch = np.array([r[1] for r in rows], dtype=np.int64)
    schedules = np.array([r[2] for r in rows], dtype=float).reshape(-1, 2, 4)
    first = np.array([r[3] for r in rows], dtype=float)
    pb = db.problem(synergy, "path")
    jacobians = np.array([r[4] for r in rows], dtype=float).reshape(-1, len(pb.rows), len(pb.free))
    per = [{"branch": k, "seed_schedule": sch, "seed_distance_after_first_step": b["distance_after_first_step"],
            "starts": b["starts"], "stored": int((branch == k).sum()),
            "largest_distance_after_first_step": float(first[branch == k].max()) if (branch == k).any() else None}
           for (k, sch), b in zip(seeds, others)]
    header = {"format": BRANCHES_FORMAT_3D, "kind": BRANCHES_KIND_3D, "model": "3d", "synergy": synergy,
              "criteria": "path", "inputs": list(LAW_INPUTS), "box": BRANCH_BOX.tolist(),
              "params": db.params.to_dict(), "x_star": db.x_star.tolist(), "u_star": db.u_star.tolist(),
              "branches": per, "samples": int(len(deltas)), "seed": seed}
    fname = f"{BRANCHES_NAME_3D}.npz"
    path = os.path.join(models_dir, fname)
    with atomic_write(path) as fh:
        np.savez(fh, header=np.array(json.dumps(header, sort_keys=True)),
                 deltas=deltas[idx].reshape(-1, 4), schedules=schedules, branch=branch, jacobians=jacobians)
    entry = {"file": fname, "sha256": file_sha256(path), "kind": BRANCHES_KIND_3D, "model": "3d",
             "params": db.params.to_dict(), "synergy": synergy, "criteria": "path", "inputs": list(LAW_INPUTS),
             "domain": BRANCH_BOX.tolist(), "n_samples": int(len(deltas)), "n_stored": int(len(idx)),
             "branches": [{k: v for k, v in b.items() if k != "seed_schedule"} for b in per],
             "solutions_at_reference": found["distinct_solutions"],
             "fit_seconds": round(time.perf_counter() - t0, 2), "bytes": os.path.getsize(path)}
    update_manifest(models_dir, {BRANCHES_NAME_3D: entry}, {}, seed=seed)
    return {"name": BRANCHES_NAME_3D, **entry}
