"""``slip animate BAG --out run.gif|mp4``: the hopper hopping, from a bag's /slip/markers (matplotlib)."""

from __future__ import annotations

import argparse

from .common import CliError, add_json_option, emit


def cmd_animate(args: argparse.Namespace) -> None:
    """Render the bag's markers to a GIF or MP4 (and optionally some frames to PNG)."""
    from ..io.bags import BagError, read_bag, run_parameters
    from ..reports.animation import animate, marker_frames, render_pngs
    from ..sweeps.progress import progress

    if not args.out.lower().endswith((".gif", ".mp4")):
        raise CliError(f"--out {args.out}: expected a .gif or .mp4 file name")
    if not (0 < args.fps <= 240):
        raise CliError(f"--fps {args.fps}: expected a number in (0, 240]")
    try:
        contents = read_bag(args.bag)
        frames = marker_frames(contents)
    except (BagError, ValueError) as e:
        raise CliError(str(e)) from None
    three_d = run_parameters(contents).get("model") == "3d"
    n = len(frames["t"]) if args.max_frames is None else min(args.max_frames, len(frames["t"]))
    with progress(total=n, desc="rendering", unit="frame", enabled=not args.json) as bar:
        out = animate(frames, args.out, three_d, args.fps, n, progress=lambda i, total: bar.update(1))
    pngs = render_pngs(frames, args.png_dir, three_d, list(range(0, n, max(1, n // 4)))[:4]) if args.png_dir else []
    d = {"out": out, "frames": n, "view": "side + ground track" if three_d else "side", "pngs": pngs,
         "problems": contents.problems}
    emit(args, d, lambda d: f"wrote {d['out']} ({d['frames']} frames, {d['view']} view)"
                            + "".join(f"\n  note: {p}" for p in d["problems"]))


def register(sub: argparse._SubParsersAction) -> None:
    """Add the animate verb."""
    p = sub.add_parser("animate", help="render a bag's /slip/markers as a GIF or MP4 (no Foxglove needed)")
    p.add_argument("bag", help="a bag recorded with markers (/slip/markers)")
    p.add_argument("--out", default="run.gif", help="run.gif (Pillow) or run.mp4 (ffmpeg)")
    p.add_argument("--fps", type=float, default=60.0, help="frames per second (60 = real time at 60 Hz markers)")
    p.add_argument("--max-frames", type=int, help="render at most this many frames")
    p.add_argument("--png-dir", help="also write four frames as PNGs here")
    add_json_option(p)
    p.set_defaults(fn=cmd_animate)
