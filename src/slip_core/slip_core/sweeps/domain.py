"""Where the 3D two-step deadbeat law exists, in N dimensions, by continuation over a grid.

The grid perturbs the sprinter's reference apex along the chosen components (x, vx, y, vy, z).
Wave 0 solves every point by continuation along the straight segment from the reference (the
chunks of this wave are the store's resumable tasks).  Each later wave is the paper's mesh
exploration (Carver et al. sec. III): an unsolved point whose grid neighbour along one axis is
solved is continued from that neighbour's apex and schedule; each (neighbour, point) edge is tried
once.  Waves run until no edge is left, so the sweep reaches solutions connected to the reference
through the grid even where the straight segment fails.  A wave's results are written when the
wave is complete: a kill loses at most the running wave, and a resumed sweep gives the same result.

Each *branch* is continued on its own: a branch is a solution at the reference apex (its two-step
schedule), the local one being the reference schedule itself, and every continuation of that branch
starts from it.  ``branches`` holds their schedules (``sweeps.branches`` finds them by multi-start);
the store has one part per branch (``branch-0`` is the local one), so a point belongs to every branch
whose continuation reaches it.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..control.deadbeat3d import STATE_NAMES, SYNERGIES, Deadbeat3D
from .engine import Engine, code_version, worker_cached
from .store import ArraySpec, SweepStore

#: The largest perturbation per component (m for x, y, z; m/s for vx, vy) of a domain sweep.
PERTURBATION_BOUND = {"x": 1.0, "vx": 3.0, "y": 1.0, "vy": 3.0, "z": 0.5}
#: Default range per component: Fig. 7's x and y, and a band around the gait for the others.
DEFAULT_RANGES = {"x": (-1.0, 1.0), "y": (-0.6, 0.6), "vx": (-0.5, 0.5), "vy": (-0.5, 0.5), "z": (-0.03, 0.1)}
#: A schedule whose last-step apex error is at most this (2-norm) corrects the apex.
SOLVED_TOL = 1e-6
#: Points per task of wave 0 (each a continuation from the reference of ~30 ms).
DEFAULT_CHUNK = 64
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class DomainSpec:
    """A domain sweep: synergy and criteria of the law, the perturbed components, their ranges and grid."""

    synergy: str
    criteria: str
    axes: tuple[str, ...]
    ranges: tuple[tuple[float, float], ...]
    grid: tuple[int, ...]
    chunk: int = DEFAULT_CHUNK
    #: each branch's schedule at the reference apex (8 numbers: two steps of theta, phi, k_c, k_d); () = local only
    branches: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        if (self.synergy, self.criteria) not in SYNERGIES:
            raise ValueError(f"no synergy {self.synergy!r} under {self.criteria!r} criteria; known: "
                             + ", ".join(f"{s}/{c}" for s, c in SYNERGIES))
        if not self.axes or len(set(self.axes)) != len(self.axes) or any(a not in STATE_NAMES for a in self.axes):
            raise ValueError(f"--axes {','.join(self.axes)}: expected distinct names among {', '.join(STATE_NAMES)}")
        if len(self.grid) != len(self.axes) or len(self.ranges) != len(self.axes):
            raise ValueError(f"--grid: expected {len(self.axes)} sizes (one per axis), e.g. "
                             + "x".join(["31"] * len(self.axes)))
        if any(not 1 <= n <= 1001 for n in self.grid) or math.prod(self.grid) > MAX_POINTS:
            raise ValueError(f"--grid {'x'.join(map(str, self.grid))}: 1..1001 per axis, at most {MAX_POINTS} points")
        for a, (lo, hi) in zip(self.axes, self.ranges):
            b = PERTURBATION_BOUND[a]
            if not (math.isfinite(lo) and math.isfinite(hi) and -b <= lo <= hi <= b):
                raise ValueError(f"--range {a}={lo:g}:{hi:g}: expected lo <= hi within [-{b:g}, {b:g}]")
        if not 1 <= self.chunk <= 100_000:
            raise ValueError("--chunk must be in 1..100000")
        if any(len(b) != 8 or not all(math.isfinite(v) for v in b) for b in self.branches):
            raise ValueError("each branch is a two-step schedule of 8 finite numbers")

    @property
    def n_branches(self) -> int:
        """Return how many branches are continued (1: the local one)."""
        return max(1, len(self.branches))

    @property
    def n_points(self) -> int:
        """Return the number of grid points."""
        return math.prod(self.grid)

    def axis_points(self) -> list[np.ndarray]:
        """Return the perturbation values of each axis (m or m/s)."""
        return [np.linspace(lo, hi, n) for (lo, hi), n in zip(self.ranges, self.grid)]

    def perturbations(self, idx: np.ndarray) -> np.ndarray:
        """Return the 5-vector perturbations (rows) of flat grid indices (C order over the axes)."""
        sub = np.unravel_index(np.asarray(idx), self.grid)
        out = np.zeros((np.size(idx), 5))
        for a, (name, pts) in enumerate(zip(self.axes, self.axis_points())):
            out[:, STATE_NAMES.index(name)] = pts[sub[a]]
        return out

    def to_dict(self) -> dict:
        """Return the spec as plain JSON types."""
        d = asdict(self)
        d["axes"], d["ranges"], d["grid"] = list(self.axes), [list(r) for r in self.ranges], list(self.grid)
        d["branches"] = [list(b) for b in self.branches]
        return d


def branch_part(k: int) -> str:
    """Return the store part of branch k (``branch-0`` is the one local to the reference)."""
    return f"branch-{k}"


def domain_arrays(spec: DomainSpec) -> tuple[ArraySpec, ...]:
    """Return the per-point result arrays of a domain sweep."""
    return (
        ArraySpec("solved", "bool", False),
        ArraySpec("distance", "float64", math.nan),  # 2-norm to the reference after the first step
        ArraySpec("schedule", "float64", math.nan, (8,)),  # the two steps' (theta, phi, k_c, k_d)
        ArraySpec("wave", "int16", -1),  # 0: from the reference; k: from a neighbour in wave k; -1: no law
        ArraySpec("tried", "bool", False, (2 * len(spec.axes),)),  # edge from the lower/upper neighbour per axis
    )


def _solver() -> Deadbeat3D:
    """Return this worker's Deadbeat3D (built once per process)."""
    return worker_cached("deadbeat3d", Deadbeat3D)


def _branch_start(spec: DomainSpec, db: Deadbeat3D, branch: int):
    """Return (apex, schedule) that branch's continuation starts from: the reference apex and its solution there."""
    if not spec.branches:
        return None  # the local branch: the reference schedule, as Deadbeat3D.solve starts by default
    return db.x_star.copy(), np.asarray(spec.branches[branch], dtype=float).reshape(2, 4)


def _solve(spec: DomainSpec, db: Deadbeat3D, x0: np.ndarray, start=None) -> tuple[bool, float, np.ndarray]:
    """Return (solved, first-step distance, schedule (8,)) of the two-step law at x0."""
    s = db.solve(x0, spec.synergy, spec.criteria, start=start)
    if s.ok and s.apex_error[-1] <= SOLVED_TOL:
        return True, float(s.apex_error[0]), s.controls.ravel()
    return False, math.nan, np.full(8, math.nan)


def reference_chunk(spec: DomainSpec, i: int, branch: int = 0) -> dict[str, np.ndarray]:
    """Return wave 0's arrays for task i of a branch: every point continued from the reference apex, in a worker."""
    db = _solver()
    start = _branch_start(spec, db, branch)
    a, b = i * spec.chunk, min(spec.n_points, (i + 1) * spec.chunk)
    d = spec.perturbations(np.arange(a, b))
    out = {"solved": np.zeros(b - a, bool), "distance": np.full(b - a, math.nan),
           "schedule": np.full((b - a, 8), math.nan), "wave": np.full(b - a, -1, np.int16)}
    for j in range(b - a):
        ok, dist, sch = _solve(spec, db, db.x_star + d[j], start=start)
        out["solved"][j], out["distance"][j], out["schedule"][j] = ok, dist, sch
        out["wave"][j] = 0 if ok else -1
    return out


def neighbour_chunk(spec: DomainSpec, items: list) -> list[tuple[int, bool, float, np.ndarray]]:
    """Return (point, solved, distance, schedule) per item (point, [(neighbour, its schedule), ...]), in a worker.

    Each point is continued from its solved neighbours in turn until one succeeds.
    """
    db = _solver()
    out = []
    for p, sources in items:
        x0 = db.x_star + spec.perturbations(np.array([p]))[0]
        res = (p, False, math.nan, np.full(8, math.nan))
        for q, sch in sources:
            xq = db.x_star + spec.perturbations(np.array([q]))[0]
            ok, dist, s = _solve(spec, db, x0, start=(xq, np.asarray(sch).reshape(2, 4)))
            if ok:
                res = (p, True, dist, s)
                break
        out.append(res)
    return out


def frontier(spec: DomainSpec, solved: np.ndarray, tried: np.ndarray, wave: np.ndarray) -> dict[int, list]:
    """Return {unsolved point: [(solved neighbour, edge direction) not yet tried, earliest-solved first]}.

    Points are flat grid indices; direction 2a (2a + 1) is the edge from the neighbour below (above) along axis a.
    """
    grid = np.asarray(spec.grid)
    sub = np.stack(np.unravel_index(np.arange(spec.n_points), spec.grid), axis=1)
    out: dict[int, list[tuple[int, int, int]]] = {}
    for a, side in itertools.product(range(len(grid)), (0, 1)):
        d = 2 * a + side
        q_sub = sub.copy()
        q_sub[:, a] += -1 if side == 0 else 1
        inside = (q_sub[:, a] >= 0) & (q_sub[:, a] < grid[a])
        p = np.flatnonzero(inside & ~solved & ~tried[:, d])
        q = np.ravel_multi_index(q_sub[p].T, spec.grid)
        keep = solved[q]
        for pi, qi in zip(p[keep], q[keep]):
            out.setdefault(int(pi), []).append((int(wave[qi]), d, int(qi)))
    return {p: [(q, d) for _, d, q in sorted(v)] for p, v in sorted(out.items())}


def run_domain(spec: DomainSpec, out: str, engine: Engine | None = None, resume: bool = False,
               progress: bool = True) -> dict:
    """Run (or resume) the domain sweep of every branch into the Zarr store ``out``; return its summary."""
    doc = {"kind": "domain", **spec.to_dict(), "n_states": spec.n_points, "code_version": code_version(),
           "model": "3d"}
    engine = engine or Engine()
    t0 = time.perf_counter()
    parts = [branch_part(k) for k in range(spec.n_branches)]
    edges, wave0 = 0, 0
    with engine.session():  # the cluster is reached (and its code checked) before the store is touched
        store = SweepStore.open(out, doc, parts, domain_arrays(spec), resume=resume)
        for k, part in enumerate(parts):
            todo = store.missing(part)
            wave0 += len(todo)
            label = f"domain, branch {k}, wave" if spec.n_branches > 1 else "domain, wave"
            engine.run(reference_chunk, [(i, k) for i in todo], context=spec,
                       sizes=[store.bounds(i)[1] - store.bounds(i)[0] for i in todo], desc=f"{label} 0",
                       unit="point", progress=progress,
                       on_done=lambda j, v, part=part, todo=todo: store.write(part, todo[j], v))
            edges += _explore(spec, store, part, engine, label, progress)
    summary = summarise_domain(store)
    summary["run"] = {"seconds": time.perf_counter() - t0, "wave0_tasks_run": wave0, "edges_tried": edges,
                      "store": out}
    return summary


def _explore(spec: DomainSpec, store: SweepStore, part: str, engine: Engine, label: str, progress: bool) -> int:
    """Run the mesh exploration of one branch's part until no edge is left; return the edges tried."""
    names = ("solved", "distance", "schedule", "wave", "tried")
    arr = {n: store.array(part, n) for n in names}
    key = f"waves_done:{part}"
    waves = int(store.group.attrs.get(key, 0))
    edges = 0
    while True:
        front = frontier(spec, arr["solved"], arr["tried"], arr["wave"])
        if not front:
            break
        k = waves + 1
        points = list(front)
        items = [(p, [(q, arr["schedule"][q]) for q, _ in front[p]]) for p in points]
        chunks = [items[a:a + spec.chunk] for a in range(0, len(items), spec.chunk)]
        results: list = [None] * len(chunks)
        engine.run(neighbour_chunk, [(c,) for c in chunks], context=spec, sizes=[len(c) for c in chunks],
                   desc=f"{label} {k}", unit="point", progress=progress, on_done=results.__setitem__)
        for p, ok, dist, sch in itertools.chain.from_iterable(results):
            if ok:
                arr["solved"][p], arr["distance"][p], arr["schedule"][p], arr["wave"][p] = True, dist, sch, k
        for p, edges_p in front.items():  # every edge into p has now been tried (or p is solved)
            for _, d in edges_p:
                arr["tried"][p, d] = True
            edges += len(edges_p)
        for n in names:
            store.group[part][n][:] = arr[n]
        store.group.attrs[key] = waves = k
    return edges


def summarise_domain(store: SweepStore) -> dict:
    """Return the counts of a domain store: per branch points solved from the reference and by neighbours, and
    the overlap (points in more than one branch, where the law is not unique)."""
    spec = store.spec
    parts = [p for p in store.parts() if p.startswith("branch-")]
    per, member = [], []
    for part in parts:
        wave = store.array(part, "wave")
        dist = store.array(part, "distance")
        member.append(wave >= 0)
        per.append({"branch": int(part.split("-")[1]), "in_domain": int((wave >= 0).sum()),
                    "from_reference": int((wave == 0).sum()), "from_neighbours": int((wave > 0).sum()),
                    "waves": int(store.group.attrs.get(f"waves_done:{part}", 0)),
                    "max_distance": float(np.nanmax(dist)) if np.isfinite(dist).any() else None})
    per.sort(key=lambda b: b["branch"])
    m = np.array(member) if member else np.zeros((0, 0), bool)
    local = per[0] if per else {}
    return {"synergy": spec["synergy"], "criteria": spec["criteria"], "axes": spec["axes"], "grid": spec["grid"],
            "points": int(spec["n_states"]), "in_domain": local.get("in_domain", 0),
            "from_reference": local.get("from_reference", 0), "from_neighbours": local.get("from_neighbours", 0),
            "waves": local.get("waves", 0), "max_distance": local.get("max_distance"),
            "branches": per, "in_any_branch": int(m.any(axis=0).sum()) if m.size else 0,
            "in_several_branches": int((m.sum(axis=0) > 1).sum()) if m.size else 0}
