"""check-config against hostile and subtly wrong files (issue 11, items 14-15): each test is
named after the behaviour that failed before its fix."""

import threading

import pytest

from test_config import GOOD, write
from wocfd.config import check_config

ALIAS_BOMB = """
a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]
robot: [*h,*h,*h,*h,*h,*h,*h,*h,*h]
"""


def checked(path, seconds=10.0):
    """check_config(path) in a thread, failing instead of hanging or exhausting memory."""
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("errors", check_config(path)),
                              daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"check-config took more than {seconds} s"
    assert "errors" in out, "check-config raised instead of reporting"
    return out["errors"]


def one_error(errors, key, reason):
    assert errors, "accepted"
    text = "\n".join(str(e) for e in errors)
    assert len(text) < 2000, f"an error message of {len(text)} characters"
    assert any(e.key == key and reason in e.reason for e in errors), text


def test_an_alias_bomb_is_refused_without_expanding_it(tmp_path):
    one_error(checked(write(tmp_path, ALIAS_BOMB)), "(file)", "aliases")


def test_deep_nesting_is_refused_without_a_recursion_error(tmp_path):
    text = GOOD + "calibration_notes: " + "[" * 500 + "]" * 500 + "\n"
    one_error(checked(write(tmp_path, text)), "(file)", "nested")


def test_a_huge_file_is_refused_without_reading_it(tmp_path):
    path = tmp_path / "huge.yaml"
    with open(path, "w") as f:
        f.write(GOOD)
        f.write("# " + "x" * (50 * 1024 * 1024) + "\n")
    one_error(checked(path, 3.0), "(file)", "too large")


def test_a_duplicate_key_is_an_error(tmp_path):
    text = GOOD.replace("log_level: debug", "log_level: debug\nlog_level: info")
    one_error(checked(write(tmp_path, text)), "log_level", "twice")


def test_a_nul_in_state_dir_is_an_error(tmp_path):
    text = GOOD.replace("state_dir: /tmp/wocfd-state", 'state_dir: "/tmp/wocfd\\0state"')
    one_error(checked(write(tmp_path, text)), "state_dir", "NUL")


@pytest.mark.parametrize("points, key", [
    ("{origin: [0, 0, 0], x_axis: [0, 0, 0], xy_plane: [0, 50, 0]}", "x_axis"),
    ("{origin: [0, 0, 0], x_axis: [100, 0, 0], xy_plane: [200, 0, 0]}", "xy_plane"),
], ids=["coincident-origin-and-x-axis", "collinear-xy-plane"])
def test_frame_points_that_define_no_frame_are_an_error(tmp_path, points, key):
    text = GOOD.replace("points: {origin: [0, 0, 0], x_axis: [100, 0, 0], xy_plane: [0, 50, 0]}",
                        f"points: {points}")
    one_error(checked(write(tmp_path, text)), f"work_objects[1].points.{key}", "")
