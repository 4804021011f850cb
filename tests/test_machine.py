import pytest

from wocfd.calibration.machine import (FINAL_STATES, TRANSITIONS, CalEvent, CalibrationMachine,
                                       CalState, mermaid, validate)
from wocfd.errors import TransitionNotAllowed


def test_the_table_is_valid():
    validate(TRANSITIONS)


def test_a_full_pass():
    seen = []
    m = CalibrationMachine(listener=lambda old, new, event, reason: seen.append(new))
    m.fire(CalEvent.START)
    for _ in range(5):
        m.fire(CalEvent.STEP_DONE)
    assert m.state is CalState.DONE and m.finished
    assert seen == [CalState.CAMERA_ORIENTATION, CalState.VIRTUAL_TCP, CalState.SECOND_VIEW,
                    CalState.POINTS, CalState.FRAME, CalState.DONE]


def test_cached_camera_goes_to_the_points_then_checks_the_camera():
    m = CalibrationMachine()
    assert m.fire(CalEvent.START_WITH_CAMERA) is CalState.POINTS
    assert m.fire(CalEvent.CHECK_CAMERA) is CalState.CAMERA_CHECK
    assert m.fire(CalEvent.STEP_DONE) is CalState.FRAME


def test_a_moved_camera_falls_back_to_the_camera_steps():
    m = CalibrationMachine()
    m.fire(CalEvent.START_WITH_CAMERA)
    m.fire(CalEvent.CHECK_CAMERA)
    assert m.fire(CalEvent.CAMERA_MOVED) is CalState.CAMERA_ORIENTATION


@pytest.mark.parametrize("state", [s for s in CalState if s not in FINAL_STATES and
                                   s is not CalState.IDLE])
def test_every_working_state_can_fail_and_abort(state):
    assert TRANSITIONS[(state, CalEvent.FAIL)] is CalState.FAILED
    assert TRANSITIONS[(state, CalEvent.ABORT)] is CalState.ABORTED


def test_transitions_not_in_the_table_are_refused():
    m = CalibrationMachine()
    with pytest.raises(TransitionNotAllowed, match="can't STEP_DONE when in IDLE"):
        m.fire(CalEvent.STEP_DONE)
    m.fire(CalEvent.START)
    m.fire(CalEvent.FAIL, "camera lost")
    with pytest.raises(TransitionNotAllowed):
        m.fire(CalEvent.START)
    assert m.history[-1] == ("CAMERA_ORIENTATION", "FAILED", "camera lost")


def test_validate_finds_dead_ends_and_unreachable_states():
    broken = dict(TRANSITIONS)
    del broken[(CalState.SECOND_VIEW, CalEvent.STEP_DONE)]
    del broken[(CalState.SECOND_VIEW, CalEvent.FAIL)]
    del broken[(CalState.SECOND_VIEW, CalEvent.ABORT)]
    with pytest.raises(ValueError, match="SECOND_VIEW cannot reach a final state"):
        validate(broken)
    unreachable = {k: v for k, v in TRANSITIONS.items() if v is not CalState.ABORTED}
    with pytest.raises(ValueError, match="ABORTED is unreachable"):
        validate(unreachable)
    with pytest.raises(ValueError, match="final state DONE"):
        validate({**TRANSITIONS, (CalState.DONE, CalEvent.START): CalState.IDLE})


def test_mermaid_lists_every_transition():
    text = mermaid()
    assert text.startswith("stateDiagram-v2")
    assert text.count("-->") == len(TRANSITIONS) + 1 + len(FINAL_STATES)
