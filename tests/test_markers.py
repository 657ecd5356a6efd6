"""Runs you can watch: /slip/markers from the exact trajectory, recorded, decoded and drawn."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slip_core.physics.params import PAPER_2D, PAPER_THETA0
from slip_core.runtime.visual import FrameQueue, step_frames


def test_frames_follow_the_exact_step_at_a_fixed_rate():
    state, control = (0.0, 2.5, 0.0, 0.0, 1.075), (math.radians(22.0), 0.0, 1e4, 1e4)
    frames = step_frames(state, control, PAPER_2D, rate=60.0)
    from slip_core.physics.maps import step

    r = step(state, control, PAPER_2D)
    assert len(frames) == int(r.t_apex * 60.0) + 1  # every 1/60 s of simulated time, flight and stance
    assert frames[0].body == pytest.approx(state[0:1] + (0.0, state[4]))
    stance = [f for f in frames if f.stance]
    assert stance and all(f.foot[2] == 0.0 and f.foot[0] == pytest.approx(r.foot[0]) for f in stance)
    for f in stance:  # the leg is compressed in stance, never longer than its rest length
        assert np.linalg.norm(np.subtract(f.body, f.foot)) <= PAPER_2D.leg_length + 1e-9
    descent = [f for f in frames if not f.stance and f.t < r.t_touchdown]
    for f in descent:  # in flight the leg is held at the commanded angle
        d = np.subtract(f.foot, f.body)
        assert math.degrees(math.atan2(d[0], -d[2])) == pytest.approx(22.0)


def test_frames_are_released_at_their_time_on_a_fake_clock():
    q = FrameQueue()
    frames = step_frames((0.0, 2.5, 0.0, 0.0, 1.075), (PAPER_THETA0, 0.0, 1e4, 1e4), PAPER_2D, rate=10.0)
    q.add(frames, apex_time=100.0, real_time_factor=2.0, step=3)
    assert q.due(99.9) == []
    first = q.due(100.0 + 0.15 / 2.0)  # 0.15 s of simulated time at twice real time
    assert [round(at - 100.0, 6) for at, _, _ in first] == [0.0, 0.05] and first[0][2] == 3  # stamped on the clock
    assert len(q.due(1e9)) == len(frames) - 2 and q.due(1e9) == []


@pytest.mark.ros
def test_a_recorded_run_carries_markers_an_independent_reader_decodes_and_slip_animate_draws(tmp_path):
    from ros_tools import demo
    from rosbags.highlevel import AnyReader

    s = demo(tmp_path, steps=4, record=True, real_time_factor=2.0, sim_params={"markers": True})
    assert s["steps"] == 4
    with AnyReader([Path(s["bag"])]) as r:
        conn = [c for c in r.connections if c.topic == "/slip/markers"]
        assert conn and conn[0].msgtype == "visualization_msgs/msg/MarkerArray"
        arrays = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conn)]
    assert 4 * 20 < len(arrays) <= 4 * 60  # ~0.66 s per step at 60 frames per simulated second
    kinds = [m.type for m in arrays[0].markers]
    assert kinds == [2, 5, 2, 4, 0, 9]  # sphere body, line-list leg, sphere foot, track, arrow, text
    bodies = np.array([[a.markers[0].pose.position.x, a.markers[0].pose.position.z] for a in arrays])
    assert np.all(np.diff(bodies[:, 0]) > 0) and 0.5 < bodies[:, 1].min() and bodies[:, 1].max() < 1.2
    stamps = [a.markers[0].header.stamp.sec + a.markers[0].header.stamp.nanosec * 1e-9 for a in arrays]
    assert np.all(np.diff(stamps) > 0)  # physical time of each frame
    out = tmp_path / "run.gif"
    r = subprocess.run([sys.executable, "-m", "slip_core", "animate", s["bag"], "--out", str(out), "--max-frames",
                        "12", "--png-dir", str(tmp_path / "png"), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-1500:]
    assert out.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    pngs = sorted(os.listdir(tmp_path / "png"))
    assert len(pngs) >= 3 and all((tmp_path / "png" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_the_foxglove_layout_shows_the_stacks_own_topics():
    import json
    import re

    from conftest import ROOT
    from slip_core.runtime import topics

    layout = json.load(open(os.path.join(ROOT, "src", "slip_bringup", "config", "foxglove_layout.json")))
    panels = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert set(leaves(layout["layout"])) == panels  # every configured panel is placed, and only those
    assert {p.split("!")[0] for p in panels} >= {"3D", "Plot", "DiagnosticSummary"}
    used = set(re.findall(r'"(/[a-z_/]+)', json.dumps(layout["configById"])))
    stack = {topics.absolute(t) for t in (topics.MARKERS, topics.APEX_STATE, topics.STEP_OUTCOME,
                                          topics.TOUCHDOWN_COMMAND, topics.DIAGNOSTICS)}
    assert stack <= used | {p.split(".")[0] for p in used}
    assert layout["configById"]["3D!slip"]["topics"] == {topics.absolute(topics.MARKERS): {"visible": True}}
