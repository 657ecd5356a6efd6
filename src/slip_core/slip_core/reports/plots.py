"""Every plot of the stack (matplotlib, Agg backend, PNG): evaluation, deadbeat domain, run report."""

from __future__ import annotations

import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

from ..physics.params import SlipParams  # noqa: E402
from .evaluation import Rollout


def plot_report(report: dict, out_dir: str) -> list[str]:
    """Write the run's PNG plots (matplotlib, Agg); return their paths."""
    os.makedirs(out_dir, exist_ok=True)
    s = report["series"]
    fig, ax = plt.subplots(2, 3, figsize=(14, 7))
    ax[0, 0].plot(s["step"], s["vx"], ".-")
    ax[0, 0].set_title("apex speed vx (m/s)")
    ax[0, 1].plot(s["step"], s["z"], ".-")
    ax[0, 1].set_title("apex height z (m)")
    ax[0, 2].semilogy(s["step"], np.maximum(s["distance_to_fixed_point"], 1e-12), ".-")
    ref = report.get("reference", {"model": "2d"})
    ax[0, 2].set_title("relative distance to the " + ("reference gait (3D, current lane)" if ref["model"] == "3d"
                                                      else "fixed point (2D)"))
    ax[1, 0].plot(np.degrees(s["touchdown_angle"]), ".-")
    ax[1, 0].set_title("touchdown angle applied (deg)")
    for m in report["missed_steps"]:
        ax[1, 0].axvline(m, color="r", alpha=0.3)
    if s["solve_ms"]:
        ax[1, 1].hist(s["solve_ms"], bins=40)
    ax[1, 1].set_title("solve time (ms)")
    if s["latency_ms"]:
        ax[1, 2].hist(s["latency_ms"], bins=40)
    ax[1, 2].set_title("apex -> command latency (ms)")
    for a in ax[0]:
        a.set_xlabel("step")
    fig.suptitle(f"{', '.join(report['run_ids'])}: {report['steps']} steps, {report['falls']} falls, "
                 f"{report['deadline_misses']} deadline misses")
    fig.tight_layout()
    p = os.path.join(out_dir, "run_report.png")
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths = [p]
    bd = report.get("latency_breakdown", {})
    if bd.get("steps"):
        paths.append(plot_latency_breakdown(bd, os.path.join(out_dir, "latency_breakdown.png")))
    if any(abs(v) > 0 for v in s["y"]):
        fig, a = plt.subplots(figsize=(10, 3.5))
        a.plot(s["x"], s["y"], "o-", label="apex")
        a.plot(s["foot_x"], s["foot_y"], "r*", ms=9, label="foot placement")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
        a.set_title("ground track")
        a.legend()
        fig.tight_layout()
        p = os.path.join(out_dir, "ground_track.png")
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_results(results: dict[str, list[Rollout]], x_star: np.ndarray, out_dir: str, params: SlipParams) -> list[str]:
    """Write Fig. 5 (stabilised region per controller) and Fig. 6 (rollout from (2.5, 1.075)); return paths."""
    os.makedirs(out_dir, exist_ok=True)
    names = list(results)
    paths = []
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    for ax, name in zip(axes.flat, names):
        rs = results[name]
        vx = np.array([r.initial[0] for r in rs])
        z = np.array([r.initial[1] for r in rs])
        ok = np.array([r.stabilized for r in rs])
        conv = np.array([r.converged(x_star) for r in rs])
        ax.scatter(vx[ok], z[ok], s=60, c="0.6", marker="s", label="stabilised")
        ax.scatter(vx[conv], z[conv], s=14, c="tab:green", marker="o", label="converged (1 %)")
        ax.scatter(vx[~ok], z[~ok], s=20, c="tab:red", marker="x", label="fell")
        ax.plot(*x_star, "k+", ms=12, mew=2)
        ax.set_title(f"{name}: {100 * ok.mean():.1f} % stabilised")
        ax.set_xlabel("apex speed vx (m/s)")
        ax.set_ylabel("apex height z (m)")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = os.path.join(out_dir, "fig5_stabilised_region.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for name in names:
        r = next((r for r in results[name] if np.allclose(r.initial, (2.5, 1.075))), None)
        if r is None:
            continue
        k = np.arange(len(r.states))
        st = np.array(r.states)
        axes[0, 0].plot(k, st[:, 0], "o-", label=name)
        axes[0, 1].plot(k, st[:, 1], "o-", label=name)
        kk = np.arange(1, len(r.commands) + 1)
        axes[0, 2].plot(kk, np.degrees([c[0] for c in r.commands]), "o-", label=name)
        axes[1, 0].semilogy(kk, np.maximum(np.array(r.costs, dtype=float), 1e-12), "o-", label=name)
        axes[1, 1].semilogy(kk, np.array(r.solve_times) * 1e3, "o-", label=name)
        axes[1, 2].plot(kk, np.array(r.deadlines) * 1e3, "o-", label=name)
    titles = ["apex speed vx (m/s)", "apex height z (m)", "touchdown angle (deg)", "predicted one-step cost",
              "solve time (ms)", "apex-to-touchdown time = deadline (ms)"]
    for ax, t in zip(axes.flat, titles):
        ax.set_title(t)
        ax.set_xlabel("step")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("From (vx, z) = (2.5, 1.075): paper Fig. 6")
    fig.tight_layout()
    p = os.path.join(out_dir, "fig6_rollout_2.5_1.075.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
def plot_domain(res: dict, path: str) -> str:
    """Write the domain map PNG (shade = distance from one-step correction, white = no law)."""
    fig, ax = plt.subplots(figsize=(7, 5))
    d = np.ma.masked_invalid(res["distance"].T)
    # as in the paper: brightest green = one-step correction, darker = farther (white = no law)
    cmap = LinearSegmentedColormap.from_list("carver", ["#66ff33", "#0b3d0b"])
    im = ax.pcolormesh(res["x"], res["y"], d, cmap=cmap, shading="nearest")
    fig.colorbar(im, ax=ax, label="2-norm to the reference after step 1 (0 = one-step correction)")
    ax.plot(0, 0, "k*", ms=12)
    ax.set_xlabel(res.get("x_label", "initial in-line perturbation x (m)"))
    ax.set_ylabel(res.get("y_label", "initial lateral perturbation y (m)"))
    note = f"\n{res['note']}" if res.get("note") else ""
    ax.set_title(f"domain of the two-step deadbeat law, synergies {res['synergy']} (white: no law){note}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_latency_breakdown(bd: dict, path: str) -> str:
    """Write the per-step stacked stages (apex -> command received) and a histogram per stage; return path."""
    from ..runtime.latency import STAGES

    stages = [k for k in STAGES if k != "apply"]  # apply is the wait for the deadline, not latency
    steps = np.array(bd["steps"])
    fig, ax = plt.subplots(1, 2, figsize=(15, 5), gridspec_kw={"width_ratios": [2, 1]})
    bottom = np.zeros(len(steps))
    for k in stages:
        v = np.nan_to_num(np.array(bd["series_ms"][k]), nan=0.0).clip(min=0.0)
        ax[0].bar(steps, v, bottom=bottom, width=1.0, label=k, linewidth=0)
        bottom += v
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("ms from the apex (physical time)")
    ax[0].set_title("apex -> command received, stage by stage")
    ax[0].legend(fontsize=8, ncol=3)
    lo = 1e-3
    for k in stages:
        v = np.array([x for x in bd["series_ms"][k] if np.isfinite(x)]).clip(min=lo)
        if v.size:
            ax[1].hist(v, bins=np.logspace(-3, 2, 60), histtype="step", label=k)
    ax[1].set_xscale("log")
    ax[1].set_xlabel("ms")
    ax[1].set_ylabel("steps")
    ax[1].set_title("per-stage histogram")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


#: Shades per branch: the local branch in the paper's greens, the others in blues, purples, oranges.
BRANCH_COLOURS = (("#66ff33", "#0b3d0b"), ("#7fd4ff", "#08306b"), ("#e0b3ff", "#3f007d"), ("#ffd27f", "#7f2704"))


def _draw_two_steps(ax_top, ax_side, legs: list, label: str | None = None) -> None:
    """Draw two steps' trajectories (flight blue, stance red, apexes blue circles, feet red asterisks)."""
    for tr in legs:
        p, ph = tr.position, tr.phase
        for flight in (True, False):
            m = (ph == 0) | (ph == 3) if flight else (ph == 1) | (ph == 2)
            if m.any():
                colour = "tab:blue" if flight else "tab:red"
                ax_top.plot(p[m, 0], p[m, 1], ".", ms=1.2, color=colour)
                if ax_side is not None:
                    ax_side.plot(p[m, 0], p[m, 2], ".", ms=1.2, color=colour)
        ax_top.plot(*tr.result.foot, "r*", ms=7)
        for ax in (ax_top, ax_side):
            if ax is not None:
                ax.plot(p[0, 0], p[0, 1] if ax is ax_top else p[0, 2], "o", mfc="none", mec="tab:blue", ms=5)
    last = legs[-1].position[-1]
    ax_top.plot(last[0], last[1], "o", mfc="none", mec="tab:blue", ms=5, label=label)
    if ax_side is not None:
        ax_side.plot(last[0], last[2], "o", mfc="none", mec="tab:blue", ms=5)


def plot_branches_slice(res: dict, path: str) -> str:
    """Write Fig. 7 as the paper draws it: one shade per branch over the (x, y) slice, the overlap outlined,
    and (right) five two-step trajectories from selected initial perturbations; return path."""
    fig, (ax, at) = plt.subplots(1, 2, figsize=(15, 5.8), gridspec_kw={"width_ratios": [1.1, 1]})
    x, y = res["x"], res["y"]
    dmax = max((float(np.nanmax(d)) for d in res["distances"] if np.isfinite(d).any()), default=1.0)
    for k in reversed(range(len(res["distances"]))):  # the local branch on top: the tongue occludes the rest
        if not np.isfinite(res["distances"][k]).any():
            continue
        d = np.ma.masked_invalid(res["distances"][k].T)
        cmap = LinearSegmentedColormap.from_list(f"branch{k}", BRANCH_COLOURS[k % len(BRANCH_COLOURS)])
        im = ax.pcolormesh(x, y, d, cmap=cmap, shading="nearest", vmin=0.0, vmax=dmax)
        fig.colorbar(im, ax=ax, pad=0.01, fraction=0.04,
                     label=f"branch {k}{' (local)' if k == 0 else ''}: 2-norm after step 1")
    if res.get("overlap") is not None and res["overlap"].any():
        ax.contour(x, y, res["overlap"].T.astype(float), levels=[0.5], colors="k", linewidths=1.2)
        ax.contourf(x, y, res["overlap"].T.astype(float), levels=[0.5, 1.5], colors="none", hatches=["///"])
    ax.plot(0, 0, "k*", ms=12)
    ax.set_xlabel("initial in-line perturbation x (m)")
    ax.set_ylabel("initial lateral perturbation y (m)")
    ax.set_title(f"two-step deadbeat law, synergies {res['synergy']}: one shade per branch\n"
                 "hatched: several branches (the law is not unique); white: no law", fontsize=9)
    for legs in res.get("trajectories", []):
        _draw_two_steps(at, None, legs)
    at.set_xlabel("x (m)")
    at.set_ylabel("y (m)")
    at.set_title("five corrections (blue: flight, red: stance, circles: apexes, *: feet)", fontsize=9)
    at.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_two_maneuvers(res: dict, path: str) -> str:
    """Write Fig. 8(b)/(c): two corrections of one initial apex, from two branches, top and side views."""
    n = len(res["maneuvers"])
    fig, axes = plt.subplots(2, n, figsize=(6.5 * n, 6.5), squeeze=False, sharex="col")
    for j, m in enumerate(res["maneuvers"]):
        _draw_two_steps(axes[0, j], axes[1, j], m["legs"])
        axes[0, j].set_title(f"({'bc'[j] if j < 2 else j}) branch {m['branch']}: {m['caption']}\n"
                             f"2-norm after step 1 {m['distance']:.3f}", fontsize=9)
        axes[0, j].set_ylabel("y (m)")
        axes[1, j].set_ylabel("z (m)")
        axes[1, j].set_xlabel("x (m)")
    fig.suptitle(f"two maneuvers from the same initial apex (perturbation {res['perturbation']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_branch_pushes(doc: dict, path: str) -> str:
    """Write the seeded pushes of ``slip deadbeat-pushes`` in two projections, marked by who corrects each in two
    steps (the local branch, only all branches, neither); return path."""
    d = np.asarray(doc["deltas"], dtype=float)  # vx, y, vy, z deviations
    local = np.asarray(doc["controllers"]["local"]["corrected_mask"], dtype=bool)
    every = np.asarray(doc["controllers"]["all branches"]["corrected_mask"], dtype=bool)
    groups = [(local, "o", "tab:blue", f"the local branch ({int(local.sum())})"),
              (every & ~local, "^", "tab:orange", f"only the other branches ({int((every & ~local).sum())})"),
              (~every, "x", "0.4", f"neither ({int((~every).sum())})")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, (i, j), (xl, yl) in zip(axes, ((1, 2), (0, 3)),
                                    (("lateral offset y (m)", "lateral speed vy (m/s)"),
                                     ("forward speed change vx (m/s)", "apex height change z (m)"))):
        for mask, marker, colour, label in groups:
            ax.scatter(d[mask, i], d[mask, j], marker=marker, c=colour, s=22, label=label)
        ax.plot(0, 0, "k*", ms=12)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    axes[0].legend(fontsize=8, title="corrected in two steps by", title_fontsize=8)
    fig.suptitle(f"{doc['pushes']} seeded pushes of the 3D sprinter (seed {doc['seed']}), E1s path law: "
                 "the local branch against all branches", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_engine_map(doc: dict, path: str) -> str:
    """Write the apex error against the foot mass share, one line per contact setting (PNG); return the path."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    by_contact: dict = {}
    for r in doc["settings"]:
        s = r["settings"]
        by_contact.setdefault((s["contact"], s["dt"], s["mu"]), []).append(r)
    for (c, dt, mu), rs in sorted(by_contact.items(), reverse=True):
        rs = sorted(rs, key=lambda r: r["settings"]["foot_mass"])
        fm = [r["settings"]["foot_mass"] for r in rs]
        label = f"contact {c * 1e3:g} ms, dt {dt * 1e3:g} ms, mu {mu:g}"
        ax[0].loglog(fm, [r["dvx_ms"]["median"] for r in rs], "o-", label=label)
        ax[1].loglog(fm, [r["dz_m"]["median"] for r in rs], "o-", label=label)
    ax[0].set_title("|vx engine - vx exact| at the next apex, median (m/s)")
    ax[1].set_title("|z engine - z exact| at the next apex, median (m)")
    for a in ax:
        a.set_xlabel("foot mass / total mass")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"MuJoCo hopper against the exact map, paper grid ({doc['exact_successes']} exact successes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
