"""The calibration state machine: one explicit table of states and transitions.

One calibration run is one pass from IDLE to a final state. Each working state is a step of the
paper (DESIGN.md §4). Pairs not in the table raise :class:`~wocfd.errors.TransitionNotAllowed`.
``python -m wocfd.calibration.machine --mermaid`` prints the diagram.
"""

from __future__ import annotations

import enum
import sys
from collections.abc import Callable, Mapping
from typing import Final

from ..errors import TransitionNotAllowed


class CalState(str, enum.Enum):
    IDLE = "IDLE"
    CAMERA_ORIENTATION = "CAMERA_ORIENTATION"   # paper II-A
    VIRTUAL_TCP = "VIRTUAL_TCP"                 # paper II-B 1-4
    SECOND_VIEW = "SECOND_VIEW"                 # paper II-B 5
    CAMERA_CHECK = "CAMERA_CHECK"               # a cached camera calibration: still right?
    POINTS = "POINTS"                           # paper II-C, II-D
    FRAME = "FRAME"                             # paper II-E
    DONE = "DONE"
    FAILED = "FAILED"
    ABORTED = "ABORTED"


class CalEvent(str, enum.Enum):
    START = "START"                       # no camera calibration yet: begin with step A
    START_WITH_CAMERA = "START_WITH_CAMERA"  # cached camera calibration: go to the points
    CHECK_CAMERA = "CHECK_CAMERA"         # points measured with the cache: check the camera
    CAMERA_MOVED = "CAMERA_MOVED"         # the cached camera model no longer fits: redo A-C
    STEP_DONE = "STEP_DONE"
    FAIL = "FAIL"
    ABORT = "ABORT"


FINAL_STATES: Final = frozenset({CalState.DONE, CalState.FAILED, CalState.ABORTED})
WORKING_STATES: Final = (CalState.CAMERA_ORIENTATION, CalState.VIRTUAL_TCP, CalState.SECOND_VIEW,
                         CalState.CAMERA_CHECK, CalState.POINTS, CalState.FRAME)

TRANSITIONS: Final[Mapping[tuple[CalState, CalEvent], CalState]] = {
    (CalState.IDLE, CalEvent.START): CalState.CAMERA_ORIENTATION,
    (CalState.IDLE, CalEvent.START_WITH_CAMERA): CalState.POINTS,
    (CalState.POINTS, CalEvent.CHECK_CAMERA): CalState.CAMERA_CHECK,
    (CalState.CAMERA_CHECK, CalEvent.STEP_DONE): CalState.FRAME,
    (CalState.CAMERA_CHECK, CalEvent.CAMERA_MOVED): CalState.CAMERA_ORIENTATION,
    (CalState.CAMERA_ORIENTATION, CalEvent.STEP_DONE): CalState.VIRTUAL_TCP,
    (CalState.VIRTUAL_TCP, CalEvent.STEP_DONE): CalState.SECOND_VIEW,
    (CalState.SECOND_VIEW, CalEvent.STEP_DONE): CalState.POINTS,
    (CalState.POINTS, CalEvent.STEP_DONE): CalState.FRAME,
    (CalState.FRAME, CalEvent.STEP_DONE): CalState.DONE,
    # Errors and aborts, spelled out for every working state.
    (CalState.CAMERA_ORIENTATION, CalEvent.FAIL): CalState.FAILED,
    (CalState.VIRTUAL_TCP, CalEvent.FAIL): CalState.FAILED,
    (CalState.SECOND_VIEW, CalEvent.FAIL): CalState.FAILED,
    (CalState.CAMERA_CHECK, CalEvent.FAIL): CalState.FAILED,
    (CalState.POINTS, CalEvent.FAIL): CalState.FAILED,
    (CalState.FRAME, CalEvent.FAIL): CalState.FAILED,
    (CalState.IDLE, CalEvent.ABORT): CalState.ABORTED,
    (CalState.CAMERA_ORIENTATION, CalEvent.ABORT): CalState.ABORTED,
    (CalState.VIRTUAL_TCP, CalEvent.ABORT): CalState.ABORTED,
    (CalState.SECOND_VIEW, CalEvent.ABORT): CalState.ABORTED,
    (CalState.CAMERA_CHECK, CalEvent.ABORT): CalState.ABORTED,
    (CalState.POINTS, CalEvent.ABORT): CalState.ABORTED,
    (CalState.FRAME, CalEvent.ABORT): CalState.ABORTED,
}


def validate(table: Mapping[tuple[CalState, CalEvent], CalState]) -> None:
    """Every state is reachable from IDLE, every non-final state can reach a final state, and
    final states have no way out.

    :raises ValueError: naming the offending state"""
    edges: dict[CalState, set[CalState]] = {s: set() for s in CalState}
    for (src, _), dst in table.items():
        if src in FINAL_STATES:
            raise ValueError(f"final state {src.value} has an outgoing transition")
        edges[src].add(dst)
    reachable = _closure({CalState.IDLE}, edges)
    for state in CalState:
        if state not in reachable:
            raise ValueError(f"state {state.value} is unreachable from IDLE")
        if state not in FINAL_STATES and not (_closure({state}, edges) & FINAL_STATES):
            raise ValueError(f"state {state.value} cannot reach a final state")


def _closure(start: set[CalState], edges: dict[CalState, set[CalState]]) -> set[CalState]:
    seen, todo = set(start), list(start)
    while todo:
        for nxt in edges[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


validate(TRANSITIONS)

Listener = Callable[[CalState, CalState, CalEvent, str], None]


class CalibrationMachine:
    """Holds the current state and applies events through :data:`TRANSITIONS`."""

    def __init__(self, listener: Listener | None = None):
        self.state = CalState.IDLE
        self.history: list[tuple[str, str, str]] = []
        self._listener = listener

    @property
    def finished(self) -> bool:
        return self.state in FINAL_STATES

    def fire(self, event: CalEvent, reason: str = "") -> CalState:
        """Apply ``event``; returns the new state.

        :raises TransitionNotAllowed: when the table has no such transition"""
        key = (self.state, event)
        if key not in TRANSITIONS:
            raise TransitionNotAllowed(f"can't {event.value} when in {self.state.value}")
        old, self.state = self.state, TRANSITIONS[key]
        self.history.append((old.value, self.state.value, reason))
        if self._listener is not None:
            self._listener(old, self.state, event, reason)
        return self.state


def mermaid(table: Mapping[tuple[CalState, CalEvent], CalState] = TRANSITIONS) -> str:
    """The table as a Mermaid state diagram."""
    lines = ["stateDiagram-v2", "    [*] --> IDLE"]
    for (src, event), dst in table.items():
        lines.append(f"    {src.value} --> {dst.value}: {event.value}")
    lines += [f"    {s.value} --> [*]" for s in sorted(FINAL_STATES, key=lambda s: s.value)]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] == ["--mermaid"]:
        print(mermaid())
    else:
        print("usage: python -m wocfd.calibration.machine --mermaid", file=sys.stderr)
        sys.exit(2)
