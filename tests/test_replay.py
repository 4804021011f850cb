"""``wocfd replay``: recorded runs in tests/data/runs are recomputed exactly, and a changed
detector is reported (a regression check in the style of gpsd's recorded logs)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wocfd.replay import ReplayError, replay_run

RUNS = Path(__file__).parent / "data" / "runs"


@pytest.mark.parametrize("name", ["cal-full", "verify"])
def test_a_recorded_run_replays_exactly(name):
    report = replay_run(RUNS / name)
    assert report.recorded_outcome == report.replayed_outcome == "DONE"
    assert report.differences == []
    np.testing.assert_array_equal(report.replayed_base_T_wobj, report.recorded_base_T_wobj)


def test_a_changed_detector_shows_as_differences(monkeypatch):
    from wocfd import vision

    def shift(detection):  # a detector that moved by a twentieth of a pixel
        return dataclasses.replace(detection, u=detection.u + 0.05)

    find_cusp, detect_cusps = vision.find_cusp, vision.detect_cusps
    monkeypatch.setattr(vision, "find_cusp", lambda *a, **k: shift(find_cusp(*a, **k)))
    monkeypatch.setattr(vision, "detect_cusps",
                        lambda *a, **k: [shift(d) for d in detect_cusps(*a, **k)])
    report = replay_run(RUNS / "verify")
    wheres = [d.where for d in report.differences]
    assert sum("cusp px" in w for w in wheres) == 8          # every image of the run
    assert "frame" in wheres or any("commanded" in w for w in wheres)
    assert not report.identical


def test_the_command_prints_the_frame_and_exits_by_the_outcome(tmp_path):
    done = subprocess.run([sys.executable, "-m", "wocfd", "replay", str(RUNS / "verify")],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "replayed frame: xyz" in done.stdout and "identical" in done.stdout
    as_json = subprocess.run([sys.executable, "-m", "wocfd", "replay", "--json",
                              str(RUNS / "verify")], capture_output=True, text=True, timeout=120,
                             check=False)
    doc = json.loads(as_json.stdout)
    assert doc["identical"] and doc["replayed"]["xyz_mm"] == doc["recorded"]["xyz_mm"]
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(RUNS / "verify" / "record.json", bare / "record.json")
    failed = subprocess.run([sys.executable, "-m", "wocfd", "replay", str(bare)],
                            capture_output=True, text=True, timeout=120, check=False)
    assert failed.returncode == 1 and "DIVERGED" in failed.stdout  # no raw images to replay


def test_a_record_without_replay_inputs_is_refused(tmp_path):
    record = json.loads((RUNS / "verify" / "record.json").read_text())
    del record["replay"]
    (tmp_path / "record.json").write_text(json.dumps(record))
    with pytest.raises(ReplayError, match="no replay inputs"):
        replay_run(tmp_path)
