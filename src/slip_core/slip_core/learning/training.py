"""Offline trainer: simulate step datasets, fit surrogates, write model files and the manifest.

``models/manifest.json`` lists every artefact with its kind, state/control definitions and
training domain, physical parameters, training-data hash, seed, test metrics, library versions
and the sha256 of the file.  Files are written to a temporary name and renamed, so a failed
run leaves no partial model behind.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..artifacts.manifest import update_manifest
from ..physics.params import PAPER_2D, SPRINTER_3D, ControlBounds, SlipParams
from ..sweeps.engine import Engine
from .datasets import Dataset, paper_dataset, simulate, sobol_design, sprinter_dataset
from .estimators import fit_surrogate

#: Relative error counted as "within 90 % accuracy" (Bhounsule et al., sec. 5).
ACCURACY_TOLERANCE = 0.10
TEST_FRACTION = 0.25


@dataclass(frozen=True)
class ModelSpec:
    """One artefact to train: a name, a surrogate kind and the dataset design it is fitted on."""

    name: str
    kind: str
    design: str  # "paper-grid" (theta) or "sobol-kd" (theta, k_d)


DEFAULT_SPECS = (
    ModelSpec("p2", "p2", "paper-grid"),
    ModelSpec("gp", "gp", "paper-grid"),
    ModelSpec("nn", "nn", "paper-grid"),
    ModelSpec("p2-kd", "p2", "sobol-kd"),
    ModelSpec("gp-kd", "gp", "sobol-kd"),
    ModelSpec("nn-kd", "nn", "sobol-kd"),
    ModelSpec("p2-3d", "p2", "sobol-3d"),
    ModelSpec("nn-3d", "nn", "sobol-3d"),
)
#: The 3D design: 2^12 Sobol points around the sprinter gait (GP is left out: O(n^3) on ~3000 points).
SOBOL_3D_LOG2 = 12

#: Sobol design of the stiffness-controlled 2D map: apex box of the paper, theta 5..60 deg, k_d.
SOBOL_KD_LOG2 = 12


def make_dataset(design: str, params: SlipParams, seed: int, progress: bool = True,
                 engine: Engine | None = None) -> Dataset:
    """Return the simulated dataset of a design name."""
    if design == "paper-grid":
        return paper_dataset(params, progress=progress, engine=engine)
    if design == "sobol-kd":
        b = ControlBounds()
        bounds = np.array([[0.5, 5.0], [0.95 * params.leg_length, 1.15 * params.leg_length],
                           list(b.touchdown_angle), list(b.stiffness_decompression)])
        pts = sobol_design(bounds, 2**SOBOL_KD_LOG2, seed)
        return simulate(pts[:, :2], pts[:, 2:], ("touchdown_angle", "stiffness_decompression"), params,
                        "sobol-kd", progress=progress, engine=engine)
    if design == "sobol-3d":
        return sprinter_dataset(SPRINTER_3D, SOBOL_3D_LOG2, seed, progress=progress, engine=engine)
    raise ValueError(f"unknown design {design!r}; known: paper-grid, sobol-kd, sobol-3d")


def split(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (train, test) index arrays, 75 % / 25 %, shuffled with the seed."""
    from sklearn.model_selection import train_test_split

    idx = np.arange(n)
    tr, te = train_test_split(idx, test_size=TEST_FRACTION, random_state=seed, shuffle=True)
    return np.sort(tr), np.sort(te)


def metrics(y_true: np.ndarray, y_pred: np.ndarray, names: tuple[str, ...]) -> dict:
    """Return per-output RMSE, max abs error and the share within 90 % accuracy (percent)."""
    out = {}
    for j, n in enumerate(names):
        e = y_pred[:, j] - y_true[:, j]
        rel = np.abs(e) / np.maximum(np.abs(y_true[:, j]), 1e-12)
        out[n] = {"rmse": float(np.sqrt(np.mean(e**2))), "max_error": float(np.max(np.abs(e))),
                  "within_90pct_accuracy": float(100.0 * np.mean(rel <= ACCURACY_TOLERANCE))}
    return out


def train(
    specs: tuple[ModelSpec, ...] = DEFAULT_SPECS,
    models_dir: str = "models",
    params: SlipParams = PAPER_2D,
    seed: int = 0,
    progress: bool = True,
    dataset_path: str | None = None,
    engine: Engine | None = None,
    datasets: dict[str, Dataset] | None = None,
    provenance: dict | None = None,
    settings: dict[str, dict] | None = None,
) -> dict:
    """Train the given specs, write their files and the manifest; return {name: manifest entry}.

    ``datasets`` are given datasets by design name (e.g. the robot's own steps from its bags), used instead
    of simulating; ``provenance`` is added to every entry and dataset record (e.g. the bags' run ids);
    ``settings`` are estimator settings per surrogate kind (e.g. ``{"gp": {"basis": "gls"}}``).
    """
    from tqdm import tqdm

    datasets = dict(datasets or {})
    if dataset_path is not None:
        ds = Dataset.load(dataset_path)
        if not ds.params.matches(params):
            raise ValueError(f"{dataset_path}: dataset was simulated with {ds.params.to_dict()}, "
                             f"but training was asked for {params.to_dict()}")
        datasets[ds.design] = ds
    entries, ds_info = {}, {}
    with tqdm(total=len(specs), desc="training", unit="model", disable=not progress) as bar:
        for spec in specs:
            if spec.design not in datasets:
                datasets[spec.design] = make_dataset(spec.design, params, seed, progress, engine)
            ds = datasets[spec.design]
            ok = np.flatnonzero(ds.success)
            if ok.size == 0:
                raise ValueError(f"dataset {spec.design}: no successful steps to fit")
            x = np.hstack([ds.states[ok], ds.controls[ok]])
            y = ds.next_states[ok]
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
                raise ValueError(f"dataset {spec.design}: NaN or inf among the successful steps")
            tr, te = split(ok.size, seed)
            bar.set_postfix_str(f"{spec.name} on {tr.size} steps")
            t0 = time.perf_counter()
            model = fit_surrogate(spec.kind, x[tr], y[tr], ds.state_names, ds.control_names, ds.output_names,
                                  ds.params, seed=seed, **(settings or {}).get(spec.kind, {}))
            fit_s = time.perf_counter() - t0
            met = metrics(y[te], model.predict(x[te]), ds.output_names)
            met_train = metrics(y[tr], model.predict(x[tr]), ds.output_names)
            model.info.update(name=spec.name, design=spec.design, dataset_sha256=ds.sha256())
            fname = f"{spec.name}.npz"
            sha = model.save(os.path.join(models_dir, fname))
            entries[spec.name] = {
                "file": fname, "sha256": sha, "kind": spec.kind, "design": spec.design,
                "state_names": list(ds.state_names), "control_names": list(ds.control_names),
                "output_names": list(ds.output_names), "domain": model.domain.tolist(),
                "params": ds.params.to_dict(), "dataset_sha256": ds.sha256(), "seed": seed,
                "n_train": int(tr.size), "n_test": int(te.size), "constants_per_output": model.n_constants(),
                "estimator": model.info["estimator"], "fit_settings": model.info["settings"],
                "fit_seconds": round(fit_s, 3),
                "metrics_test": met, "metrics_train": met_train,
                "bytes": os.path.getsize(os.path.join(models_dir, fname)),
                **(provenance or {}),
            }
            ds_info[spec.design] = {"sha256": ds.sha256(), "inputs": int(ds.codes.size),
                                    "successes": int(ds.success.sum()), **(provenance or {})}
            bar.update(1)
    update_manifest(models_dir, entries, ds_info, seed)
    return entries


def paper_accuracy_table(entries: dict) -> list[dict]:
    """Return rows comparing the within-90 % accuracy of p2/gp/nn with the paper's numbers."""
    paper = {"p2": (87.0, 100.0), "gp": (91.0, 100.0), "nn": (91.0, 100.0)}
    rows = []
    for name, (pvx, pz) in paper.items():
        e = entries.get(name)
        if not e:
            continue
        mt = e["metrics_test"]
        rows.append({"model": name, "vx_ours": mt["vx"]["within_90pct_accuracy"], "vx_paper": pvx,
                     "z_ours": mt["z"]["within_90pct_accuracy"], "z_paper": pz,
                     "rmse_vx": mt["vx"]["rmse"], "rmse_z": mt["z"]["rmse"],
                     "max_err_vx": mt["vx"]["max_error"], "max_err_z": mt["z"]["max_error"]})
    return rows


__all__ = ["ModelSpec", "DEFAULT_SPECS", "train", "metrics", "split", "make_dataset", "paper_accuracy_table"]
