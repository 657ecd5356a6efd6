"""The robot's own steps, read back from its bags: (apex, applied command, next apex) records to learn from.

Per step the record is the apex the controller was given (``/slip/apex_state``, as sensed), the
command the simulator applied (``/slip/step_outcome``: with exploration dither, not the plant's
unseen actuation noise) and the next apex the step reached (the outcome's, before any injected
perturbation or reset); a failed step is kept as a failure code.  Bags of different plants are not
mixed unless asked for: a surrogate fitted to two plants is a model of neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..learning.datasets import Dataset
from ..physics.params import PAPER_2D
from ..physics.plant import Plant
from .bags import BagError, read_bag, run_parameters

#: The designs of the two datasets a set of bags gives: theta only, and theta with k_d.
BAG_DESIGN, BAG_DESIGN_KD = "bags", "bags-kd"


@dataclass(frozen=True)
class BagSteps:
    """The step records of some bags, the plant they ran on and where they came from."""

    states: np.ndarray  # (N, 2) vx, z
    controls: np.ndarray  # (N, 4) theta, phi, k_c, k_d as applied
    next_states: np.ndarray  # (N, 2), NaN on failure
    codes: np.ndarray  # (N,) Failure codes
    run_ids: tuple[str, ...]
    plant: Plant
    notes: tuple[str, ...]  # damage or skipped steps, per bag

    def dataset(self, kd: bool = False) -> Dataset:
        """Return the records as a Dataset of the nominal 2D model (theta, or theta and k_d, as controls)."""
        cols = [0, 3] if kd else [0]
        names = ("touchdown_angle", "stiffness_decompression") if kd else ("touchdown_angle",)
        return Dataset(self.states, self.controls[:, cols], self.next_states, self.codes, ("vx", "z"), names,
                       PAPER_2D, BAG_DESIGN_KD if kd else BAG_DESIGN)


def bag_plant(params: dict) -> Plant:
    """Return the plant a run's recorded parameters name (the model itself when there are none)."""
    sim = params.get("sim_params", {}) if isinstance(params, dict) else {}
    return Plant.from_sim(sim)


def read_steps(bags: list[str], mix_plants: bool = False) -> BagSteps:
    """Return the step records of 2D bags (BagError in one line for a bag that has none, or mixed plants)."""
    rows: list[tuple] = []
    run_ids, notes, plants = [], [], {}
    for bag in bags:
        contents = read_bag(bag, ["/slip/apex_state", "/slip/step_outcome"])
        params = run_parameters(contents)
        if params.get("model", "2d") != "2d":
            raise BagError(f"{bag}: a {params.get('model')} run; slip train --from-bags fits the 2D model")
        try:
            plant = bag_plant(params)
        except (ValueError, TypeError) as e:
            raise BagError(f"{bag}: recorded plant parameters are not valid ({e})") from None
        plants[bag] = plant
        apex = {int(m.step): m for m in contents.messages.get("/slip/apex_state", [])}
        n = 0
        for o in contents.messages.get("/slip/step_outcome", []):
            a = apex.get(int(o.step))
            if a is None:
                continue
            nxt = (o.next_vx, o.next_z) if o.success else (np.nan, np.nan)
            rows.append(((a.vx, a.z), (o.touchdown_angle, o.azimuth, o.stiffness_compression,
                                       o.stiffness_decompression), nxt, int(o.failure)))
            n += 1
        if n == 0:
            raise BagError(f"{bag}: no step records (apex states with their step outcomes)")
        run_ids.append(str(params.get("run_id") or contents.metadata.get("slip_run", {}).get("run_id", bag)))
        notes += [f"{bag}: {p}" for p in contents.problems]
    distinct = set(plants.values())
    if len(distinct) > 1 and not mix_plants:
        first = next(iter(plants.items()))
        other = next(kv for kv in plants.items() if kv[1] != first[1])
        raise BagError(f"bags of different plants: {first[0]} ({first[1].options() or 'the model'}) and "
                       f"{other[0]} ({other[1].options() or 'the model'}); pass --mix-plants to fit them together")
    s = np.array([r[0] for r in rows], dtype=float)
    c = np.array([r[1] for r in rows], dtype=float)
    y = np.array([r[2] for r in rows], dtype=float)
    codes = np.array([r[3] for r in rows], dtype=np.int64)
    plant = next(iter(distinct)) if len(distinct) == 1 else Plant()
    return BagSteps(s, c, y, codes, tuple(run_ids), plant, tuple(notes))
