"""Where the 3D two-step deadbeat law exists, in N dimensions, by continuation over a grid.

The grid perturbs the sprinter's reference apex along the chosen components (x, vx, y, vy, z).
Wave 0 solves every point by continuation along the straight segment from the reference (the
chunks of this wave are the store's resumable tasks).  Each later wave is the paper's mesh
exploration (Carver et al. sec. III): an unsolved point whose grid neighbour along one axis is
solved is continued from that neighbour's apex and schedule; each (neighbour, point) edge is tried
once.  Waves run until no edge is left, so the sweep reaches solutions connected to the reference
through the grid even where the straight segment fails.  A wave's results are written when the
wave is complete: a kill loses at most the running wave, and a resumed sweep gives the same result.

Each *branch* is continued on its own, into its own store part (``branch-0`` is the local one, the
reference schedule's).  With ``branches="all"`` the sweep also looks for the others: a multi-start of
the Newton solve at the reference apex (``sweeps.branches``), and at every boundary point of a branch a
local multi-start around its schedule, which finds the other sheet of a fold.  Each new solution seeds
a branch (its apex and schedule, kept in the store so a resumed sweep continues the same branches),
continued from the seed along the straight segment to every grid point, then by the mesh exploration.
A point belongs to every branch whose continuation reaches it with a schedule of its own: where a
continuation lands on another branch's solution, the point stays that branch's only.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from ..control.deadbeat3d import STATE_NAMES, SYNERGIES, Deadbeat3D
from .branches import BranchSearch, find_branches, levenberg_marquardt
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
    branches: str = "local"  # 'local': the branch of the reference schedule; 'all': every branch found
    search_log2: int = 15  # branches='all': the reference multi-start scans 2**search_log2 schedules ...
    search_starts: int = 128  # ... and polishes this many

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
        if self.branches not in ("local", "all"):
            raise ValueError(f"--branches {self.branches!r}: expected local or all")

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


#: Units the schedules are compared in: rad for the angles, 1e4 N/m for the stiffnesses.
SCHEDULE_SCALE = np.tile([1.0, 1.0, 1e4, 1e4], 2)
#: At most this many branches per sweep (the local one included).
MAX_BRANCHES = 4
#: Local multi-start at a boundary point: steps along the Jacobian's most singular direction (where the other
#: sheet of a fold lies), and random starts around the schedule with these spreads (scaled controls).
BOUNDARY_STEPS = (0.03, 0.06, 0.1, 0.15, 0.2, 0.3)
BOUNDARY_SPREADS, BOUNDARY_RANDOM = (0.03, 0.1, 0.2), 24


def _branch_start(db: Deadbeat3D, seed) -> tuple[np.ndarray, np.ndarray] | None:
    """Return (apex, schedule) a branch's continuation starts from (None: the reference and its schedule)."""
    if seed is None:
        return None  # the local branch: Deadbeat3D.solve starts from the reference by default
    return db.x_star + np.asarray(seed["perturbation"], dtype=float), np.asarray(seed["schedule"]).reshape(2, 4)


def _solve(spec: DomainSpec, db: Deadbeat3D, x0: np.ndarray, start=None) -> tuple[bool, float, np.ndarray]:
    """Return (solved, first-step distance, schedule (8,)) of the two-step law at x0."""
    s = db.solve(x0, spec.synergy, spec.criteria, start=start)
    if s.ok and s.apex_error[-1] <= SOLVED_TOL:
        return True, float(s.apex_error[0]), s.controls.ravel()
    return False, math.nan, np.full(8, math.nan)


def reference_chunk(spec: DomainSpec, i: int, seed: dict | None = None) -> dict[str, np.ndarray]:
    """Return wave 0's arrays for task i of a branch: every point continued from its seed (default the reference)."""
    db = _solver()
    start = _branch_start(db, seed)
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


def boundary_chunk(spec: DomainSpec, items: list) -> list[tuple[int, list[list[float]]]]:
    """Return (point, [schedules (8,) of other solutions]) per item (point, its branch's schedule), in a worker.

    A local multi-start: Levenberg-Marquardt from steps along the most singular direction of the residual's
    Jacobian (near a fold the other sheet lies along it) and from seeded random perturbations of the
    schedule (seed = the point's index, so the answer does not depend on the worker).
    """
    db = _solver()
    pb = db.problem(spec.synergy, spec.criteria, 0)
    out = []
    for p, sch in items:
        x0 = db.x_star + spec.perturbations(np.array([p]))[0]
        v_own = pb.free_of(np.asarray(sch))
        rng = np.random.default_rng(p)
        _, jac = pb.residual_jac(x0, v_own)
        weak = np.linalg.svd(jac)[2][-1] if jac is not None else np.zeros_like(v_own)
        starts = [v_own + sign * a * weak for a in BOUNDARY_STEPS for sign in (1.0, -1.0)]
        starts += [v_own + rng.normal(0.0, BOUNDARY_SPREADS[i % len(BOUNDARY_SPREADS)], v_own.size)
                   for i in range(BOUNDARY_RANDOM)]
        found: list[np.ndarray] = []
        for start in starts:
            v, res, _it = levenberg_marquardt(pb, x0, start, 100, db.tol)
            if res <= db.tol and np.max(np.abs(v - v_own)) > 1e-4 and all(np.max(np.abs(v - f)) > 1e-4
                                                                          for f in found):
                found.append(v)
        out.append((int(p), [pb.to_schedule(v).ravel().tolist() for v in found]))
    return out


def run_domain(spec: DomainSpec, out: str, engine: Engine | None = None, resume: bool = False,
               progress: bool = True) -> dict:
    """Run (or resume) the domain sweep of every branch into the Zarr store ``out``; return its summary."""
    doc = {"kind": "domain", **spec.to_dict(), "n_states": spec.n_points, "code_version": code_version(),
           "model": "3d"}
    engine = engine or Engine()
    t0 = time.perf_counter()
    edges, wave0 = 0, 0
    with engine.session():  # the cluster is reached (and its code checked) before the store is touched
        store = SweepStore.open(out, doc, [branch_part(0)], domain_arrays(spec), resume=resume)
        seeds = [None] + list(store.group.attrs.get("branch_seeds", []))
        if spec.branches == "all" and "reference_search" not in store.group.attrs:
            seeds += _reference_seeds(spec, engine, progress)
            store.group.attrs["reference_search"] = True
            store.group.attrs["branch_seeds"] = seeds[1:]
        k = 0
        while k < len(seeds):
            part = branch_part(k)
            if part not in store.parts():
                store.add_part(part, domain_arrays(spec))
            todo = store.missing(part)
            wave0 += len(todo)
            label = f"domain, branch {k}, wave" if spec.branches == "all" else "domain, wave"
            engine.run(reference_chunk, [(i, seeds[k]) for i in todo], context=spec,
                       sizes=[store.bounds(i)[1] - store.bounds(i)[0] for i in todo], desc=f"{label} 0",
                       unit="point", progress=progress,
                       on_done=lambda j, v, part=part, todo=todo: store.write(part, todo[j], v))
            edges += _explore(spec, store, part, engine, label, progress)
            _keep_own_solutions(store, k)
            key = f"boundary_searched:{part}"
            if spec.branches == "all" and not store.group.attrs.get(key) and len(seeds) < MAX_BRANCHES:
                new = _boundary_seeds(spec, store, k, engine, progress)
                seeds += new[: MAX_BRANCHES - len(seeds)]
                store.group.attrs["branch_seeds"] = seeds[1:]
                store.group.attrs[key] = True
            k += 1
    summary = summarise_domain(store)
    summary["run"] = {"seconds": time.perf_counter() - t0, "wave0_tasks_run": wave0, "edges_tried": edges,
                      "store": out}
    return summary


def _reference_seeds(spec: DomainSpec, engine: Engine, progress: bool) -> list[dict]:
    """Return a seed per non-local solution at the reference apex (multi-start; the E1/E2/G trajectory laws)."""
    try:
        search = BranchSearch(synergy=spec.synergy, criteria=spec.criteria, samples_log2=spec.search_log2,
                              starts=spec.search_starts)
    except ValueError:  # no two-step law under these criteria: no multi-start
        return []
    found = find_branches(search, engine=engine, progress=progress)
    return [{"perturbation": [0.0] * 5, "schedule": list(np.ravel(b["schedule"])), "found": "reference"}
            for b in found["branches"] if not b["local"]]


def _boundary_seeds(spec: DomainSpec, store: SweepStore, k: int, engine: Engine, progress: bool) -> list[dict]:
    """Return a seed per solution of another sheet found at the boundary points of branch k (one per point)."""
    solved = store.array(branch_part(k), "solved")
    sch = store.array(branch_part(k), "schedule")
    grid = np.asarray(spec.grid)
    sub = np.stack(np.unravel_index(np.arange(spec.n_points), spec.grid), axis=1)
    boundary = []
    for p in np.flatnonzero(solved):
        for a in range(len(grid)):
            for d in (-1, 1):
                q = sub[p].copy()
                q[a] += d
                if 0 <= q[a] < grid[a] and not solved[np.ravel_multi_index(q, spec.grid)]:
                    boundary.append(int(p))
                    break
            else:
                continue
            break
    items = [(p, sch[p].tolist()) for p in boundary]
    chunks = [items[a:a + 8] for a in range(0, len(items), 8)]
    results: list = [None] * len(chunks)
    engine.run(boundary_chunk, [(c,) for c in chunks], context=spec, sizes=[len(c) for c in chunks],
               desc=f"domain, branch {k}, other sheets at its boundary", unit="point", progress=progress,
               on_done=results.__setitem__)
    known = [store.array(branch_part(j), "schedule") for j in range(k + 1)]  # what every branch so far has there
    others = {}
    for p, found in itertools.chain.from_iterable(results):
        for f in found:
            if not any(same_schedule(np.asarray(f), s[p]) for s in known):
                others.setdefault(p, f)
    # one seed: the boundary point farthest from the reference along the grid, whose other sheet is then
    # continued over the whole slice (further seeds come from that branch's own boundary)
    if not others:
        return []
    p = max(sorted(others), key=lambda q: float(np.linalg.norm(spec.perturbations(np.array([q]))[0])))
    return [{"perturbation": spec.perturbations(np.array([p]))[0].tolist(), "schedule": others[p],
             "found": f"boundary of branch {k} at grid point {p}"}]


def same_schedule(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return True where two (rows of) 8-number schedules are one solution: within 1e-4 rad and 1 N/m."""
    return np.all(np.abs((np.asarray(a) - np.asarray(b)) / SCHEDULE_SCALE) < 1e-4, axis=-1)


def _keep_own_solutions(store: SweepStore, k: int) -> None:
    """Unmark the points of branch k whose schedule is an earlier branch's there (the same solution)."""
    if k == 0:
        return
    part = branch_part(k)
    mine = store.array(part, "schedule")
    wave = store.array(part, "wave")
    same = np.zeros(wave.size, bool)
    for j in range(k):
        same |= same_schedule(mine, store.array(branch_part(j), "schedule")) & (wave >= 0)
    if same.any():
        g = store.group[part]
        for name, fill in (("solved", False), ("distance", math.nan), ("wave", -1)):
            a = store.array(part, name)
            a[same] = fill
            g[name][:] = a
        s = store.array(part, "schedule")
        s[same] = math.nan
        g["schedule"][:] = s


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
    for b, seed in zip(per[1:], store.group.attrs.get("branch_seeds", [])):
        b["seed"] = seed.get("found", "")
    m = np.array(member) if member else np.zeros((0, 0), bool)
    local = per[0] if per else {}
    return {"synergy": spec["synergy"], "criteria": spec["criteria"], "axes": spec["axes"], "grid": spec["grid"],
            "points": int(spec["n_states"]), "in_domain": local.get("in_domain", 0),
            "from_reference": local.get("from_reference", 0), "from_neighbours": local.get("from_neighbours", 0),
            "waves": local.get("waves", 0), "max_distance": local.get("max_distance"),
            "branches": per, "in_any_branch": int(m.any(axis=0).sum()) if m.size else 0,
            "in_several_branches": int((m.sum(axis=0) > 1).sum()) if m.size else 0}
