"""Basins of attraction: which initial apexes (vx, z) each 2D controller recovers from.

Every state of a vx x z grid runs ``steps`` exact steps with the controller in the loop (the closed
loop of ``slip eval``, :func:`slip_core.control.rollout.rollout`).  Per state the sweep keeps the
steps survived, the failure, whether and after which step the apex stayed within 1 % of x* (the rule
of ``slip eval``), and the final distance: max over components of |x - x*| / |x*|, so converged
means distance <= 0.01.  Solves run without a wall-clock budget (they stop on their own iteration
limits), so a sweep gives the same result on any machine load and any number of workers.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..artifacts.bundle import ModelBundle
from ..control.factory import CONTROLLER_NAMES, make_controller
from ..control.regulator import paper_regulator
from ..control.rollout import rollout
from ..physics.failures import Failure
from ..physics.params import PAPER_2D, SlipParams
from .engine import Engine, code_version, worker_cached
from .store import ArraySpec, SweepStore

#: The per-state results of a basin sweep, per controller.
BASIN_ARRAYS = (
    ArraySpec("survived", "int16", -1),  # steps completed (= steps when it never failed)
    ArraySpec("failure", "int8", -1),  # Failure code of the failing step, 0 when none
    ArraySpec("converged", "bool", False),  # within CONVERGED_TOL of x* after the last step
    ArraySpec("converged_step", "int16", -1),  # first step after which it stays within tol, -1 never
    ArraySpec("distance", "float64", math.nan),  # final max_i |x_i - x*_i| / |x*_i|, NaN after a failure
)
#: States per task by default: about a second of work for the surrogate NLQRs, ~10 s for nlqr-exact.
DEFAULT_CHUNK = 400


@dataclass(frozen=True)
class Axis:
    """A grid axis: n points from lo to hi inclusive (``lo:hi:n`` on the command line)."""

    lo: float
    hi: float
    n: int

    @classmethod
    def parse(cls, text: str, what: str) -> Axis:
        """Return the axis of 'lo:hi:n' (ValueError naming the option otherwise)."""
        parts = text.split(":")
        try:
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        except (IndexError, ValueError):
            raise ValueError(f"--{what} {text!r}: expected lo:hi:n, e.g. 0.5:5:200") from None
        if len(parts) != 3 or not (math.isfinite(lo) and math.isfinite(hi)) or not 1 <= n <= 2000 or hi < lo:
            raise ValueError(f"--{what} {text!r}: expected finite lo <= hi and 1 <= n <= 2000")
        return cls(lo, hi, n)

    def points(self) -> np.ndarray:
        """Return the n grid points."""
        return np.linspace(self.lo, self.hi, self.n)


@dataclass(frozen=True)
class BasinSpec:
    """What a basin sweep computes; with the code version and model hashes it is the store's identity."""

    controllers: tuple[str, ...]
    vx: Axis
    z: Axis
    steps: int = 10
    chunk: int = DEFAULT_CHUNK
    enforce_touchdown: bool = True
    params: SlipParams = PAPER_2D

    def __post_init__(self) -> None:
        bad = [c for c in self.controllers if c not in CONTROLLER_NAMES]
        if bad or not self.controllers:
            raise ValueError(f"unknown controller(s) {bad}; known: {', '.join(CONTROLLER_NAMES)}")
        if not 1 <= self.steps <= 1000 or not 1 <= self.chunk <= 100_000:
            raise ValueError("--steps must be in 1..1000 and --chunk in 1..100000")

    @property
    def n_states(self) -> int:
        """Return the number of grid states (vx.n * z.n)."""
        return self.vx.n * self.z.n

    def states(self, a: int, b: int) -> np.ndarray:
        """Return grid states [a, b) as (vx, z) rows, vx-major (state i is (vx[i // nz], z[i % nz]))."""
        i = np.arange(a, b)
        return np.column_stack([self.vx.points()[i // self.z.n], self.z.points()[i % self.z.n]])

    def to_dict(self) -> dict:
        """Return the spec as plain JSON types."""
        d = asdict(self)
        d["controllers"] = list(self.controllers)
        d["params"] = self.params.to_dict()
        return d


def basin_chunk(context: tuple, controller: str, i: int) -> dict[str, np.ndarray]:
    """Return the result arrays of task i (states [i * chunk, ...)) for one controller, in a worker."""
    bundle, spec = context
    ctl = worker_cached((bundle.sha256, controller, spec.enforce_touchdown, spec.params),
                        lambda: make_controller(controller, bundle.unpack(), spec.params,
                                                enforce_touchdown=spec.enforce_touchdown))
    x_star = paper_regulator(spec.params).x0
    a, b = i * spec.chunk, min(spec.n_states, (i + 1) * spec.chunk)
    states = spec.states(a, b)
    out = {s.name: np.full(len(states), s.fill, dtype=s.dtype) for s in BASIN_ARRAYS}
    for j, x0 in enumerate(states):
        r = rollout(ctl, tuple(x0), spec.params, n_steps=spec.steps, budget=math.inf)
        out["survived"][j] = len(r.states) - 1
        out["failure"][j] = Failure[r.failure].value
        out["converged"][j] = r.converged(x_star)
        k = r.steps_to_converge(x_star)
        out["converged_step"][j] = -1 if k is None else k
        if r.stabilized:
            out["distance"][j] = float(np.max(np.abs(np.asarray(r.states[-1]) - x_star) / np.abs(x_star)))
    return out


def run_basin(spec: BasinSpec, models_dir: str, out: str, engine: Engine | None = None, resume: bool = False,
              progress: bool = True) -> dict:
    """Run (or resume) the basin sweep into the Zarr store ``out``; return its summary (see summarise_basin)."""
    bundle = ModelBundle.from_dir(models_dir)
    for c in spec.controllers:  # fail fast, here, on a model that does not load
        make_controller(c, models_dir, spec.params, enforce_touchdown=spec.enforce_touchdown)
    doc = {"kind": "basin", **spec.to_dict(), "n_states": spec.n_states, "code_version": code_version(),
           "model_hashes": bundle.model_hashes(), "x_star": paper_regulator(spec.params).x0.tolist()}
    engine = engine or Engine()
    with engine.session():  # the cluster is reached (and its code checked) before the store is touched
        store = SweepStore.open(out, doc, spec.controllers, BASIN_ARRAYS, resume=resume)
        tasks = [(c, i) for c in spec.controllers for i in store.missing(c)]
        skipped = len(spec.controllers) * store.n_chunks - len(tasks)
        t0 = time.perf_counter()
        engine.run(basin_chunk, tasks, context=(bundle, spec),
                   sizes=[store.bounds(i)[1] - store.bounds(i)[0] for _, i in tasks],
                   desc="basin", unit="state", progress=progress,
                   on_done=lambda k, values: store.write(tasks[k][0], tasks[k][1], values))
    summary = summarise_basin(store)
    summary["run"] = {"tasks_run": len(tasks), "tasks_skipped": skipped, "seconds": time.perf_counter() - t0,
                      "workers": engine.workers if engine.scheduler is None else None, "store": out}
    return summary


def summarise_basin(store: SweepStore) -> dict:
    """Return per controller: stabilised and converged shares (%), basin area (m/s x m) and mean steps to converge."""
    spec = store.spec
    vx, z = spec["vx"], spec["z"]
    box = (vx["hi"] - vx["lo"]) * (z["hi"] - z["lo"])
    out = {"grid": [vx["n"], z["n"]], "steps": spec["steps"], "box_area": box, "controllers": {}}
    for c in spec["controllers"]:
        survived = store.array(c, "survived")
        conv = store.array(c, "converged")
        step = store.array(c, "converged_step")
        done = survived >= 0
        out["controllers"][c] = {
            "stabilized_pct": 100.0 * float(np.mean(survived[done] == spec["steps"])) if done.any() else math.nan,
            "converged_pct": 100.0 * float(np.mean(conv[done])) if done.any() else math.nan,
            "basin_area": box * float(np.mean(conv[done])) if done.any() else math.nan,
            "mean_steps_to_converge": float(np.mean(step[conv])) if conv.any() else math.nan,
            "states_done": int(done.sum()),
        }
    out["complete"] = store.complete()
    return out

