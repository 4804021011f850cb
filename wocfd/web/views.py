"""What the web page and the HTTP API show, as plain JSON-ready data (mm and degrees), built
from the daemon's status, the store and the state-machine table. Pure functions except where a
``store`` is passed in; no HTTP here."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .. import geometry
from ..calibration.machine import FINAL_STATES, TRANSITIONS, CalEvent, CalState
from ..errors import ErrorCode
from ..server import Status, pose_tuple

#: error events: drawn below the main path in the diagram
_SIDE_EVENTS = (CalEvent.FAIL, CalEvent.ABORT)


def status_doc(status: Status, *, robot_error: str, camera_error: str, web_actions: bool,
               run_id: str = "") -> dict[str, Any]:
    """The command port's STATUS with the device reasons and the diagram state."""
    if status.state == "BUSY":
        machine_state = status.step or CalState.IDLE.value
    elif status.state == "DONE":
        machine_state = CalState.DONE.value
    elif status.state == "ERROR":
        machine_state = (CalState.ABORTED if status.code == ErrorCode.ABORTED
                         else CalState.FAILED).value
    else:
        machine_state = CalState.IDLE.value
    return {"state": status.state, "verb": status.verb, "work_object": status.wobj or None,
            "percent": status.percent, "step": status.step, "code": status.code or None,
            "missing": list(status.missing), "machine_state": machine_state,
            "status_line": ",".join(["OK", "STATUS", *status.fields()]),
            "devices": {"robot": {"ready": not robot_error, "error": robot_error},
                        "camera": {"ready": not camera_error, "error": camera_error}},
            "run_id": run_id or None, "actions": web_actions}


def machine_diagram(table: Mapping = TRANSITIONS) -> dict[str, Any]:
    """States placed for drawing, from the transition table alone: the main path (every event
    but FAIL and ABORT) in columns by longest distance from IDLE, the states only errors lead
    to in a second row."""
    main = {(src, ev): dst for (src, ev), dst in table.items() if ev not in _SIDE_EVENTS}
    column: dict[CalState, int] = {CalState.IDLE: 0}
    changed = True
    while changed:  # longest path over an acyclic table (validate() checked it ends)
        changed = False
        for (src, _), dst in main.items():
            if src in column and column.get(dst, -1) < column[src] + 1:
                column[dst] = column[src] + 1
                changed = True
    side = [s for s in CalState if s not in column]
    width = max(column.values()) + 1
    nodes = [{"id": s.value, "col": c, "row": 0, "final": s in FINAL_STATES}
             for s, c in sorted(column.items(), key=lambda kv: kv[1])]
    for i, state in enumerate(side):
        col = round((i + 1) * (width - 1) / (len(side) + 1))
        nodes.append({"id": state.value, "col": col, "row": 1, "final": state in FINAL_STATES})
    edges = [{"from": src.value, "to": dst.value, "event": ev.value,
              "side": ev in _SIDE_EVENTS} for (src, ev), dst in table.items()]
    return {"columns": width, "rows": 2 if side else 1, "nodes": nodes, "edges": edges}


def frame_doc(base_T_wobj: np.ndarray) -> dict[str, Any]:
    """A frame in mm/deg (as RESULT) and in the UR form (as POSE)."""
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(base_T_wobj)
    pose = pose_tuple(base_T_wobj)
    return {"xyz_mm": [round(float(v), 3) for v in xyz],
            "rpy_deg": [round(float(v), 4) for v in rpy],
            "ur_pose": [float(v) for v in pose.strip("()").split(",")[1:]],
            "ur_pose_text": "p[" + pose.strip("()").split(",", 1)[1] + "]",
            "base_T_wobj": np.asarray(base_T_wobj, float).tolist()}


def result_doc(stored) -> dict[str, Any]:
    details = stored.details or {}
    return {"run_id": stored.run_id, "time_utc": stored.time_utc, **frame_doc(stored.base_T_wobj),
            "uncertainty_mm": _num(details.get("uncertainty_mm")),
            "uncertainty_deg": _num(details.get("uncertainty_deg")),
            "residual_mm": _num(details.get("residual_mm")),
            "residuals_mm": details.get("residuals_mm", {}),
            "camera_calibration_reused": stored.camera_calibration_reused,
            "stats": details.get("stats", {})}


def work_object_doc(spec, current, error: str = "") -> dict[str, Any]:
    return {"id": spec.id, "name": spec.name,
            "points": [{"role": p.role, "name": p.name, "nominal_mm": p.nominal_mm.tolist()}
                       for p in spec.points],
            "nominal": frame_doc(spec.nominal_base_T_wobj),
            "current": None if current is None else result_doc(current),
            "error": error or None}


def drift_series(history: list, verify_runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The drift plot's points, oldest first: each CAL's change from the CAL before it, and each
    VERIFY's drift from the frame it checked (mm and deg)."""
    points = []
    previous = None
    for stored in history:
        if previous is not None:
            mm, rad = geometry.frame_error(stored.base_T_wobj, previous.base_T_wobj)
            points.append({"time_utc": stored.time_utc, "kind": "CAL", "run_id": stored.run_id,
                           "drift_mm": mm, "drift_deg": math.degrees(rad)})
        previous = stored
    for run in verify_runs:
        if run.get("drift_mm") is not None:
            points.append({"time_utc": run["finished_utc"] or run["started_utc"],
                           "kind": "VERIFY", "run_id": run["run_id"],
                           "drift_mm": run["drift_mm"], "drift_deg": run["drift_deg"],
                           "passed": run["passed"]})
    points.sort(key=lambda p: p["time_utc"] or "")
    return points


def run_summary(record: Mapping[str, Any]) -> dict[str, Any]:
    """One line of the runs list, from an audit record."""
    verify = ((record.get("result") or {}).get("verify") or {})
    wobj = record.get("work_object") or {}
    return {"run_id": record.get("run_id"), "verb": record.get("verb"),
            "work_object": wobj.get("id"), "work_object_name": wobj.get("name"),
            "full": bool(record.get("full")), "origin": record.get("origin") or "",
            "outcome": record.get("outcome"), "code": record.get("code"),
            "message": record.get("message") or "",
            "started_utc": record.get("started_utc"), "finished_utc": record.get("finished_utc"),
            "wall_s": (record.get("timings") or {}).get("wall_s"),
            "images": len(record.get("images") or []), "moves": len(record.get("moves") or []),
            "drift_mm": verify.get("drift_mm"), "drift_deg": verify.get("drift_deg"),
            "passed": verify.get("passed")}


def run_doc(record: Mapping[str, Any]) -> dict[str, Any]:
    """A run in full, with the image URLs (images by index, never by file name)."""
    run_id = record.get("run_id")
    images = []
    for n, entry in enumerate(record.get("images") or [], start=1):
        base = f"/api/v1/runs/{run_id}/images/{n}"
        images.append({"n": n, "purpose": entry.get("purpose"), "t_s": entry.get("t_s"),
                       "detection": entry.get("detection"),
                       "annotated_url": base if entry.get("file") else None,
                       "raw_url": f"{base}?kind=raw" if entry.get("raw_file") else None})
    moves = [{"t_s": m.get("t_s"), "duration_s": m.get("duration_s"),
              "commanded": frame_doc(np.asarray(m["commanded"], float))["xyz_mm"],
              "reached": frame_doc(np.asarray(m["reached"], float))["xyz_mm"]}
             for m in record.get("moves") or []]
    result = record.get("result") or {}
    calibration = result.get("calibration") or {}
    return {**run_summary(record), "transitions": record.get("transitions") or [],
            "moves": moves, "images": images, "timings": record.get("timings") or {},
            "progress": record.get("progress") or [],
            "frame": frame_doc(np.asarray(calibration["base_T_wobj"], float))
            if "base_T_wobj" in calibration else None,
            "uncertainty_mm": _num(calibration.get("uncertainty_mm")),
            "uncertainty_deg": _num(calibration.get("uncertainty_deg")),
            "residual_mm": _num(calibration.get("residual_mm")),
            "stats": calibration.get("stats", {}), "verify": result.get("verify")}


def step_durations(record: Mapping[str, Any]) -> dict[str, float]:
    """Seconds spent in each state of a run, from its transitions."""
    out: dict[str, float] = {}
    transitions = record.get("transitions") or []
    for this, nxt in itertools.pairwise(transitions):
        out[this["to"]] = out.get(this["to"], 0.0) + float(nxt["t_s"]) - float(this["t_s"])
    return out


def _num(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None
