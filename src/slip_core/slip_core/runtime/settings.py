"""A node's settings as one frozen snapshot, derived from its parameter table and swapped at a step boundary.

The pattern of ros2_controllers' generate_parameter_library (``try_update_params`` once per cycle): the
node reads a typed, immutable snapshot; a run-time change proposes a whole new snapshot, which is
checked entry by entry and with the node's cross-entry rules, and waits until the node swaps it in at
the next step boundary. Adding a dynamic parameter touches the table (parameters.py) and the code
that reads its field, nothing else: there is no list of names to keep in step.

A field is named as its parameter, with dots as underscores (``plant.c`` -> ``plant_c``).
"""

from __future__ import annotations

import threading
from dataclasses import field, fields, make_dataclass, replace

from .parameters import CONTROLLER_PARAMETERS, CROSS_CHECKS, SIM_PARAMETERS, Param


def field_name(parameter: str) -> str:
    """Return the settings field of a parameter name (dots become underscores)."""
    return parameter.replace(".", "_")


class _SettingsMethods:
    """What every settings snapshot can do (mixed into the generated dataclasses)."""

    TABLE: tuple[Param, ...] = ()
    NODE: str = ""

    @classmethod
    def from_values(cls, values: dict):
        """Return the snapshot of {parameter name: value} (missing entries take the table's defaults)."""
        return cls(**{field_name(k): v for k, v in values.items() if field_name(k) in cls._FIELDS})

    def value(self, parameter: str):
        """Return the value of one parameter, by its ROS name."""
        return getattr(self, field_name(parameter))

    def values(self) -> dict:
        """Return {parameter name: value} of every entry."""
        return {p.name: getattr(self, field_name(p.name)) for p in self.TABLE}

    def with_values(self, changes: dict):
        """Return a copy with the given {parameter name: value} changes."""
        return replace(self, **{field_name(k): v for k, v in changes.items()})


def settings_type(table: tuple[Param, ...], name: str, node: str) -> type:
    """Return a frozen, keyword-only dataclass with one field per table entry (typed by its default)."""
    cls = make_dataclass(name, [(field_name(p.name), type(p.default), field(default=p.default)) for p in table],
                         bases=(_SettingsMethods,), frozen=True, kw_only=True,
                         namespace={"TABLE": table, "NODE": node,
                                    "__doc__": f"The {node} node's settings: one field per parameter of its table."})
    cls._FIELDS = frozenset(f.name for f in fields(cls))
    return cls


SimSettings = settings_type(SIM_PARAMETERS, "SimSettings", "slip_sim")
ControllerSettings = settings_type(CONTROLLER_PARAMETERS, "ControllerSettings", "slip_controller")


def _same(a, b) -> bool:
    """Return True when two parameter values are equal (an int and the same float count as equal)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == b


class LiveSettings:
    """The running snapshot of one node and the next one, validated when proposed, swapped at a step boundary.

    ``propose_all`` is the node's on-set-parameters check: the reason when the change is refused
    (read-only, wrong type, out of range, not one of the choices, or against a cross-entry rule such as
    the controller fitting the model), else '' and the whole new snapshot waits until ``swap``.
    """

    def __init__(self, current) -> None:
        self.current = current
        self._table = {p.name: p for p in current.TABLE}
        self._rules = CROSS_CHECKS.get(current.NODE, ())
        self._next = None
        self._lock = threading.Lock()

    def refusal(self, name: str, value) -> str:
        """Return why one entry's change is refused ('' when admissible, or not the table's); queues nothing."""
        p = self._table.get(name)
        if p is None:
            return ""  # not the table's (use_sim_time, ...): rclpy's own rules apply
        if not p.dynamic:
            if _same(self.current.value(name), value):
                return ""  # its own value back (ros2 param load of a dump): nothing changes
            return f"{name} is read-only while the node runs (set it at start-up)"
        return p.check(value)

    def propose_all(self, changes) -> str:
        """Queue the snapshot with every (name, value) change, or nothing: return the refusal ('' when queued).

        All or nothing, as ROS's atomic set (and ``ros2 param load``) expects: a refused value leaves
        the changes before it unqueued too.
        """
        changes = list(changes)
        for name, value in changes:
            if why := self.refusal(name, value):
                return why
        ours = {n: (float(v) if isinstance(self._table[n].default, float) else v) for n, v in changes
                if n in self._table and self._table[n].dynamic}
        with self._lock:
            candidate = (self._next or self.current).with_values(ours)
            if why := next((w for rule in self._rules if (w := rule(candidate.values()))), ""):
                return why
            if candidate != (self._next or self.current):
                self._next = candidate
        return ""

    def propose(self, name: str, value) -> str:
        """Return '' and queue the change when admissible, else the reason it is refused."""
        return self.propose_all([(name, value)])

    def pending(self) -> bool:
        """Return True when a new snapshot waits for the next step boundary."""
        return self._next is not None

    def swap(self) -> dict:
        """Make the waiting snapshot the current one (at a step boundary); return {name: value} of what changed."""
        with self._lock:
            new, self._next = self._next, None
        if new is None:
            return {}
        old, self.current = self.current.values(), new
        return {k: v for k, v in new.values().items() if not _same(old[k], v)}
