"""What a recorded run shows: the step-by-step report, foot placements, and a controller re-run on the apexes."""

from __future__ import annotations

import math

import numpy as np

from ..control.command import Controller
from ..io.bags import BagContents, run_parameters
from ..physics.maps import step
from ..physics.params import PAPER_2D, SPRINTER_3D
from ..runtime.latency import STAMPS, SUMMARISED, Stamps, time_to_seconds
from ..runtime.topics import TOPICS


# ------------------------------------------------------------------------------ analysis
def latency_breakdown(outs: list) -> dict:
    """Return per-step stage durations (ms) from the StepOutcome stamps, and their p50/p99/max.

    Bags recorded before the stamps existed give empty series.
    """
    steps: list[int] = []
    series: dict[str, list[float]] = {k: [] for k in SUMMARISED}
    for o in outs:
        st = Stamps(**{k: time_to_seconds(getattr(o, k, None)) for k in STAMPS})
        if not (math.isfinite(st.apex_time) and math.isfinite(st.command_received)):
            continue
        steps.append(int(o.step))
        for k, v in st.stages().items():
            series[k].append(v * 1e3)
    summary = {}
    for k, v in series.items():
        a = np.array([x for x in v if math.isfinite(x)])
        summary[k] = ({"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                       "max": float(a.max()), "n": int(a.size)} if a.size else {"n": 0})
    return {"steps": steps, "series_ms": series, "summary_ms": summary}



#: The 2D stack's target: the fixed point at theta* = 20 deg, z* = 1.038 m (Bhounsule et al.; slip fixed-point).
X_STAR_2D = (2.040249, 1.038)


def reference_distance(contents: BagContents, apexes: list) -> tuple[dict, list[float]]:
    """Return (the run's reference, the relative distance of every apex to it) for the run's own model.

    2D: the fixed point (vx*, z*), distance hypot(dvx/vx*, dz/z*). 3D: the sprinter's reference gait on the
    current lane y* (the run's lane schedule), distance hypot(dvx/vx*, dz/z*, vy/vx*, (y - y*)/l0).
    """
    params = run_parameters(contents)
    if params.get("model") != "3d":
        vx0, z0 = X_STAR_2D
        ref = {"model": "2d", "vx": vx0, "z": z0}
        return ref, [float(np.hypot((a.vx - vx0) / vx0, (a.z - z0) / z0)) for a in apexes]
    from ..physics.gaits import fit_sprinter_gait
    from ..runtime.schedules import parse_lane_schedule

    gait = fit_sprinter_gait()
    vx0, z0, l0 = gait.apex_speed, gait.apex_height, SPRINTER_3D.leg_length
    try:
        lanes = parse_lane_schedule(str(params.get("controller_params", {}).get("lane_change", "")))
    except (ValueError, AttributeError):
        lanes = {}
    ref = {"model": "3d", "vx": vx0, "z": z0, "lane_changes": {str(k): v for k, v in sorted(lanes.items())}}
    dist, lane = [], 0.0
    for a in apexes:
        lane = lanes.get(int(a.step), lane)
        dist.append(float(np.linalg.norm([(a.vx - vx0) / vx0, (a.z - z0) / z0, a.vy / vx0, (a.y - lane) / l0])))
    return ref, dist


def analyze(contents: BagContents) -> dict:
    """Return the per-run report: counts, misses by step, percentiles, per-step series."""
    outs = sorted(contents.messages.get("/slip/step_outcome", []), key=lambda m: m.step)
    cmds = contents.messages.get("/slip/touchdown_command", [])
    apexes = sorted(contents.messages.get("/slip/apex_state", []), key=lambda m: m.step)
    solve = np.array([c.solve_time for c in cmds if math.isfinite(c.solve_time)]) * 1e3
    lat = np.array([o.command_latency for o in outs if math.isfinite(o.command_latency)]) * 1e3
    pct = lambda a, q: float(np.percentile(a, q)) if a.size else None  # noqa: E731
    reference, dist = reference_distance(contents, apexes)
    run_ids = sorted({o.run_id for o in outs} | {a.run_id for a in apexes})
    feet = _foot_placements(contents, apexes, outs)
    controllers = sorted({c.controller for c in cmds})
    return {
        "bag": contents.path, "run_ids": run_ids, "controllers": controllers,
        "truncated": contents.truncated, "problems": contents.problems,
        "steps": len(outs), "falls": sum(1 for o in outs if not o.success),
        "deadline_misses": sum(1 for o in outs if o.deadline_missed),
        "missed_steps": [int(o.step) for o in outs if o.deadline_missed],
        "rejected": sum(1 for o in outs if o.rejected),
        "fallbacks": sum(1 for o in outs if o.fallback_applied) + sum(1 for c in cmds if c.fallback),
        "solve_p50_ms": pct(solve, 50), "solve_p99_ms": pct(solve, 99),
        "solve_max_ms": float(solve.max()) if solve.size else None,
        "latency_p50_ms": pct(lat, 50), "latency_p99_ms": pct(lat, 99),
        "latency_max_ms": float(lat.max()) if lat.size else None,
        "reference": reference,
        "final_distance_to_fixed_point": dist[-1] if dist else None,
        "series": {
            "step": [int(a.step) for a in apexes], "vx": [a.vx for a in apexes], "z": [a.z for a in apexes],
            "x": [a.x for a in apexes], "y": [a.y for a in apexes],
            "distance_to_fixed_point": dist,
            "touchdown_angle": [o.touchdown_angle for o in outs],
            "stiffness_decompression": [o.stiffness_decompression for o in outs],
            "solve_ms": solve.tolist(), "latency_ms": lat.tolist(),
            "foot_x": [f[0] for f in feet], "foot_y": [f[1] for f in feet],
            "vy": [a.vy for a in apexes],
        },
        "counts": {t: contents.count(t) for t in TOPICS},
        "latency_breakdown": latency_breakdown(outs),
    }



def _foot_placements(contents: BagContents, apexes: list, outs: list) -> list[tuple[float, float]]:
    """Return the foot placement of each step, recomputed from its apex and the applied command."""


    params = SPRINTER_3D if run_parameters(contents).get("model") == "3d" else PAPER_2D
    by_step = {a.step: a for a in apexes}
    feet = []
    for o in outs:
        a = by_step.get(o.step)
        if a is None:
            continue
        try:
            r = step((a.x, a.vx, a.y, a.vy, a.z), (o.touchdown_angle, o.azimuth, o.stiffness_compression,
                                                    o.stiffness_decompression), params)
            feet.append(r.foot)
        except ValueError:
            feet.append((math.nan, math.nan))
    return feet



def rerun_controller(contents: BagContents, controller: Controller) -> dict:
    """Return the step-by-step comparison of a controller re-run on the recorded apex stream."""
    apexes = sorted(contents.messages.get("/slip/apex_state", []), key=lambda m: m.step)
    recorded = {c.step: c for c in contents.messages.get("/slip/touchdown_command", [])}
    rows = []
    for a in apexes:
        cmd = controller.solve([a.vx, a.z])
        old = recorded.get(a.step)
        row = {"step": int(a.step), "new_touchdown_angle": cmd.touchdown_angle,
               "new_stiffness_decompression": cmd.stiffness_decompression, "new_solve_ms": cmd.solve_time * 1e3}
        if old is not None:
            row.update(recorded_controller=old.controller, recorded_touchdown_angle=old.touchdown_angle,
                       recorded_stiffness_decompression=old.stiffness_decompression,
                       d_touchdown_angle=cmd.touchdown_angle - old.touchdown_angle,
                       d_stiffness_decompression=cmd.stiffness_decompression - old.stiffness_decompression)
        rows.append(row)
    d = [abs(r["d_touchdown_angle"]) for r in rows if "d_touchdown_angle" in r]
    return {"controller": controller.name, "steps": len(rows), "compared": len(d),
            "max_abs_d_touchdown_angle": max(d) if d else None, "rows": rows}
