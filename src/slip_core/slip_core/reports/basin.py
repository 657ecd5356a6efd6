"""Basin-of-attraction plots: one PNG per controller, the paper's 90 initial conditions overlaid."""

from __future__ import annotations

import os

import numpy as np

from ..physics.params import PAPER_VX, PAPER_Z
from ..sweeps.store import SweepStore


def plot_basins(store: SweepStore, out_dir: str) -> list[str]:
    """Write basin-<controller>.png into out_dir (failed / survived / converged by step); return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap

    spec = store.spec
    vx = np.linspace(spec["vx"]["lo"], spec["vx"]["hi"], spec["vx"]["n"])
    z = np.linspace(spec["z"]["lo"], spec["z"]["hi"], spec["z"]["n"])
    steps = spec["steps"]
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    # classes: 0 not computed, 1 failed, 2 survived without converging, 3.. converged after step k (fewer is darker)
    greens = plt.get_cmap("Greens_r")(np.linspace(0.05, 0.8, steps))
    cmap = ListedColormap(["white", "#d62728", "#ffbf00", *greens])
    norm = BoundaryNorm(np.arange(-0.5, steps + 3.5), cmap.N)
    for c in spec["controllers"]:
        survived = store.array(c, "survived").reshape(len(vx), len(z))
        cstep = store.array(c, "converged_step").reshape(len(vx), len(z))
        conv = store.array(c, "converged").reshape(len(vx), len(z))
        cls = np.zeros(survived.shape, dtype=int)
        cls[survived >= 0] = 1
        cls[survived == steps] = 2
        cls[conv] = 2 + np.clip(cstep[conv], 1, steps)
        fig, ax = plt.subplots(figsize=(8.2, 4.2), dpi=110)
        dv = (vx[1] - vx[0]) / 2 if len(vx) > 1 else 0.05
        dz = (z[1] - z[0]) / 2 if len(z) > 1 else 0.005
        ax.imshow(cls.T, origin="lower", aspect="auto", cmap=cmap, norm=norm, interpolation="nearest",
                  extent=(vx[0] - dv, vx[-1] + dv, z[0] - dz, z[-1] + dz))
        pv, pz = np.meshgrid(PAPER_VX, PAPER_Z, indexing="ij")
        ax.scatter(pv.ravel(), pz.ravel(), s=9, facecolors="none", edgecolors="black", linewidths=0.6,
                   label="paper's 90 initial conditions")
        share = 100.0 * float(np.mean(conv))
        ax.set_title(f"{c}: basin over {steps} steps, {share:.1f} % of the grid converges")
        ax.set_xlabel("initial apex speed vx (m/s)")
        ax.set_ylabel("initial apex height z (m)")
        handles = [plt.Rectangle((0, 0), 1, 1, color=col) for col in ("#d62728", "#ffbf00", greens[0], greens[-1])]
        ax.legend(handles + [ax.collections[0]],
                  ["fell", "survived, not converged", "converged after step 1", f"... after step {steps}",
                   "paper's 90 points"], fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        path = os.path.join(out_dir, f"basin-{c}.png")
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths
