"""The failure codes have one definition (physics.failures) and it is the StepOutcome.msg constants."""

import os
import re

from slip_core.physics import dynamics
from slip_core.physics.failures import Failure

MSG = os.path.join(os.path.dirname(__file__), "..", "src", "slip_msgs", "msg", "StepOutcome.msg")


def msg_constants() -> dict[str, int]:
    text = open(MSG, encoding="utf-8").read()
    return {m[1]: int(m[2]) for m in re.finditer(r"^uint8\s+([A-Z_]+)\s*=\s*(\d+)", text, re.M)}


def test_failure_codes_are_the_step_outcome_constants():
    assert msg_constants() == {f.name: int(f) for f in Failure}


def test_generated_message_class_carries_the_same_constants():
    from slip_msgs.msg import StepOutcome

    assert {f.name: getattr(StepOutcome, f.name) for f in Failure} == {f.name: int(f) for f in Failure}


def test_numba_kernel_codes_come_from_the_enum():
    codes = {v for k, v in vars(dynamics).items() if re.fullmatch(r"_[A-Z_]+", k) and isinstance(v, int)}
    # every code but the engine's own (a foot that slips: the map's foot is pinned) is the map kernel's
    assert codes == {int(f) for f in Failure} - {int(Failure.FOOT_SLIPPED)}
    assert all(f.detail for f in Failure)
