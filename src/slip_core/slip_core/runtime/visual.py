"""What a viewer shows of one step: the hopper at a fixed rate of simulated time, from the exact trajectory.

``step_frames`` samples a step (apex to apex) at ``rate`` frames per simulated second, in flight and in
stance: the body, the foot (on the ground in stance; at the end of the leg, held at the commanded
touchdown angle, in flight) and whether the leg is on the ground. The simulator node turns frames into
``visualization_msgs/MarkerArray`` on /slip/markers (Foxglove, RViz) and ``slip animate`` draws the same
frames from a bag with matplotlib.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..physics.maps import trajectory
from ..physics.params import SlipParams
from ..physics.plant import Plant, engine_hopper

#: Default frame rate of the markers, frames per simulated second.
MARKER_RATE = 60.0


@dataclass(frozen=True)
class Frame:
    """The hopper at one instant: time since the step's apex (s), body and foot positions (m, world frame)."""

    t: float
    body: tuple[float, float, float]
    foot: tuple[float, float, float]
    stance: bool


def leg_direction(touchdown_angle: float, azimuth: float) -> np.ndarray:
    """Return the unit vector from the body to the foot for a touchdown angle from vertical and an azimuth (rad)."""
    return np.array([math.sin(touchdown_angle) * math.cos(azimuth), math.sin(touchdown_angle) * math.sin(azimuth),
                     -math.cos(touchdown_angle)])


def step_frames(state, control: tuple[float, float, float, float], params: SlipParams,
                rate: float = MARKER_RATE, plant: Plant | None = None) -> list[Frame]:
    """Return the frames of one step from apex ``state`` (x, vx, y, vy, z) under ``control``, every 1/rate s.

    A step that fails is drawn up to where it ended (touchdown or lift-off).  On an engine plant the
    frames are the engine's own trajectory (the foot where the engine has it), not the map's.
    """
    if plant is not None and plant.engine != "exact":
        return engine_frames(state, control, params, plant, rate)
    tr = trajectory(state, control, params)
    if tr.t.size == 0:
        return []
    leg = params.leg_length * leg_direction(control[0], control[1])
    foot_xy = tr.result.foot
    times = np.arange(0.0, float(tr.t[-1]) + 1e-12, 1.0 / rate)
    frames = []
    for t in times:
        i = int(np.clip(np.searchsorted(tr.t, t), 1, tr.t.size - 1))
        w = 0.0 if tr.t[i] == tr.t[i - 1] else (t - tr.t[i - 1]) / (tr.t[i] - tr.t[i - 1])
        body = (1 - w) * tr.position[i - 1] + w * tr.position[i]
        phase = int(tr.phase[i])
        stance = phase in (1, 2)
        if stance:
            foot = np.array([foot_xy[0], foot_xy[1], 0.0])
        elif phase == 0:
            foot = body + leg  # descending: the leg held at the commanded angle
        else:
            foot = body + params.leg_length * leg_direction(0.0, 0.0)  # ascending: the leg swung back under
        frames.append(Frame(float(t), tuple(float(v) for v in body), tuple(float(v) for v in foot), stance))
    return frames


def engine_frames(state, control: tuple[float, float, float, float], params: SlipParams, plant: Plant,
                  rate: float = MARKER_RATE) -> list[Frame]:
    """Return the frames of one step of the plant's engine hopper (its recorded trajectory), every 1/rate s.

    The first call steps the engine again and asks the hopper (this thread's) to keep each step's trace;
    after that the step the plant just took is drawn without a second engine run.
    """
    s = np.asarray(state, dtype=float).ravel()
    if s.size == 2:
        s = np.array([0.0, s[0], 0.0, 0.0, s[1]])
    hopper = engine_hopper(plant.true_params(params), plant.engine_settings())
    key = (tuple(s.tolist()), tuple(float(v) for v in control))
    if hopper.last is not None and hopper.last[0] == key:  # the step the plant just took: draw it as it was
        tr = hopper.last[1]
    else:
        _, tr = hopper.step(s, control, record=True)
        hopper.keep_trace = True  # from now on each step keeps its trace for the markers
    if tr.t.size < 2:
        return []
    frames = []
    for t in np.arange(0.0, float(tr.t[-1]) + 1e-12, 1.0 / rate):
        i = int(np.clip(np.searchsorted(tr.t, t), 1, tr.t.size - 1))
        w = 0.0 if tr.t[i] == tr.t[i - 1] else float(np.clip((t - tr.t[i - 1]) / (tr.t[i] - tr.t[i - 1]), 0.0, 1.0))
        body = (1 - w) * tr.body[i - 1] + w * tr.body[i]
        foot = (1 - w) * tr.foot[i - 1] + w * tr.foot[i]
        frames.append(Frame(float(t), tuple(float(v) for v in body), tuple(float(v) for v in foot),
                            int(tr.phase[i]) in (1, 2)))
    return frames


class FrameQueue:
    """Frames waiting for their time: each is due at its step's apex time + t / real_time_factor (node clock, s).

    That instant is also the frame's stamp: when the hopper was there, on the clock of the apex stamps.
    """

    def __init__(self, max_frames: int = 2000) -> None:
        self._q: list[tuple[float, Frame, int]] = []
        self.max_frames = max_frames
        self.dropped = 0

    def add(self, frames: list[Frame], apex_time: float, real_time_factor: float, step: int) -> None:
        """Queue a step's frames; the oldest are dropped beyond max_frames (a viewer that cannot keep up)."""
        for f in frames:
            self._q.append((apex_time + f.t / real_time_factor, f, step))
        if len(self._q) > self.max_frames:
            self.dropped += len(self._q) - self.max_frames
            del self._q[: len(self._q) - self.max_frames]

    def due(self, now: float) -> list[tuple[float, Frame, int]]:
        """Return (stamp s, frame, step) of every frame due by now, oldest first, and forget them."""
        k = 0
        while k < len(self._q) and self._q[k][0] <= now:
            k += 1
        out = self._q[:k]
        del self._q[:k]
        return out
