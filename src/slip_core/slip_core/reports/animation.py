"""The hopper hopping, drawn from a bag's /slip/markers with matplotlib (for people without Foxglove).

``marker_frames`` reads the frames back from the MarkerArray messages (body, foot, stance, footholds,
commanded leg); ``animate`` writes a GIF (Pillow) or an MP4 (ffmpeg from imageio-ffmpeg) of the side
view, plus the ground track in 3D; ``render_pngs`` writes single frames.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..runtime.topics import MARKERS, absolute  # noqa: E402

# Marker ids the simulator publishes (slip_sim_node): body, leg, foot, ground track, commanded leg, text.
BODY, LEG, FOOT, TRACK, COMMANDED, TEXT = range(6)


def marker_frames(contents) -> dict:
    """Return the frames of a bag as arrays: t (s), body (n, 3), foot (n, 3), stance (n,), commanded (n, 3), text."""
    rows = contents.messages.get(absolute(MARKERS), [])
    if not rows:
        raise ValueError(f"the bag has no {absolute(MARKERS)} (record a run with the simulator's markers:=true)")
    t, body, foot, stance, cmd, text, track = [], [], [], [], [], [], []
    for arr in rows:
        m = {mk.id: mk for mk in arr.markers}
        if BODY not in m or FOOT not in m:
            continue
        p = m[BODY].pose.position
        f = m[FOOT].pose.position
        t.append(m[BODY].header.stamp.sec + m[BODY].header.stamp.nanosec * 1e-9)
        body.append((p.x, p.y, p.z))
        foot.append((f.x, f.y, f.z))
        stance.append(m[FOOT].color.r < 0.3)  # dark foot: on the ground
        c = m.get(COMMANDED)
        cmd.append((c.points[1].x, c.points[1].y, c.points[1].z) if c is not None and len(c.points) == 2
                   else (np.nan, np.nan, np.nan))
        text.append(m[TEXT].text if TEXT in m else "")
        if TRACK in m:
            track = [(q.x, q.y) for q in m[TRACK].points]
    t0 = t[0] if t else 0.0
    return {"t": np.array(t) - t0, "body": np.array(body), "foot": np.array(foot), "stance": np.array(stance),
            "commanded": np.array(cmd), "text": text, "footholds": np.array(track).reshape(-1, 2)}


def _figure(frames: dict, three_d: bool):
    rows = 2 if three_d else 1
    fig, axes = plt.subplots(rows, 1, figsize=(9, 3.2 * rows), squeeze=False)
    side = axes[0, 0]
    b = frames["body"]
    side.set_xlim(b[0, 0] - 2.0, b[0, 0] + 2.0)  # follows the body (see _draw)
    side.set_ylim(-0.05, max(1.4, b[:, 2].max() + 0.2))
    side.set_aspect("equal")
    side.axhline(0.0, color="k", lw=1)
    side.set_xlabel("x (m)")
    side.set_ylabel("z (m)")
    side.set_title("side view")
    art = {"leg": side.plot([], [], "-", color="0.4", lw=3)[0], "body": side.plot([], [], "o", ms=12)[0],
           "cmd": side.plot([], [], "--", color="tab:orange", lw=1)[0],
           "trail": side.plot([], [], "-", color="tab:blue", lw=0.5, alpha=0.5)[0],
           "text": side.text(0.01, 0.9, "", transform=side.transAxes)}
    if three_d:
        top = axes[1, 0]
        top.set_xlim(b[:, 0].min() - 0.5, b[:, 0].max() + 0.5)
        y = np.r_[b[:, 1], frames["foot"][:, 1]]
        top.set_ylim(y.min() - 0.2, y.max() + 0.2)
        top.set_xlabel("x (m)")
        top.set_ylabel("y (m)")
        top.set_title("ground track (feet: stars)")
        art["track_body"] = top.plot([], [], "-", color="tab:blue")[0]
        art["track_feet"] = top.plot([], [], "r*", ms=8)[0]
    fig.tight_layout()
    return fig, art


def _draw(frames: dict, art: dict, i: int) -> None:
    b, f, c = frames["body"], frames["foot"], frames["commanded"]
    art["leg"].set_data([b[i, 0], f[i, 0]], [b[i, 2], f[i, 2]])
    art["body"].set_data([b[i, 0]], [b[i, 2]])
    art["cmd"].set_data([b[i, 0], c[i, 0]], [b[i, 2], c[i, 2]])
    art["trail"].set_data(b[: i + 1, 0], b[: i + 1, 2])
    art["text"].set_text(f"t = {frames['t'][i]:.2f} s   {frames['text'][i]}")
    art["leg"].axes.set_xlim(b[i, 0] - 2.0, b[i, 0] + 2.0)
    if "track_body" in art:
        art["track_body"].set_data(b[: i + 1, 0], b[: i + 1, 1])
        st = frames["stance"][: i + 1]
        art["track_feet"].set_data(f[: i + 1][st, 0], f[: i + 1][st, 1])


def animate(frames: dict, out: str, three_d: bool, fps: float = 30.0, max_frames: int | None = None,
            progress=None) -> str:
    """Write the animation to out (.gif with Pillow, .mp4 with ffmpeg); return its path."""
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    n = len(frames["t"]) if max_frames is None else min(max_frames, len(frames["t"]))
    ext = os.path.splitext(out)[1].lower()
    if ext == ".gif":
        writer = PillowWriter(fps=fps)
    elif ext == ".mp4":
        import imageio_ffmpeg

        matplotlib.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        writer = FFMpegWriter(fps=fps)
    else:
        raise ValueError(f"{out}: expected a .gif or .mp4 file name")
    fig, art = _figure(frames, three_d)
    anim = FuncAnimation(fig, lambda i: _draw(frames, art, i), frames=n, blit=False)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    anim.save(out, writer=writer, progress_callback=progress)
    plt.close(fig)
    return out


def render_pngs(frames: dict, out_dir: str, three_d: bool, indices: list[int]) -> list[str]:
    """Write the given frames as PNGs; return their paths."""
    os.makedirs(out_dir, exist_ok=True)
    fig, art = _figure(frames, three_d)
    paths = []
    for i in indices:
        _draw(frames, art, i)
        p = os.path.join(out_dir, f"frame_{i:05d}.png")
        fig.savefig(p, dpi=80)
        paths.append(p)
    plt.close(fig)
    return paths
