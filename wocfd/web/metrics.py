"""Prometheus metrics of one cell (``GET /metrics``), through ``prometheus_client`` with a
registry of its own (nothing process-global). Counters start at zero with the daemon, as
Prometheus expects of a restarted target."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from .. import __version__
from .views import step_durations

_RUN_BUCKETS = (1, 2, 5, 10, 20, 30, 60, 120, 300, 600)
_STEP_BUCKETS = (0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 120)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class CellMetrics:
    """The metric families; :meth:`run_finished` feeds them from a run's audit record."""

    def __init__(self):
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        Gauge("wocfd_info", "wocfd version", ["version"], registry=r).labels(__version__).set(1)
        self.runs = Counter("wocfd_runs", "Finished runs by verb, outcome and error code",
                            ["verb", "outcome", "code"], registry=r)
        self.run_seconds = Histogram("wocfd_run_duration_seconds", "Wall time of a run",
                                     ["verb"], buckets=_RUN_BUCKETS, registry=r)
        self.step_seconds = Histogram("wocfd_step_duration_seconds",
                                      "Wall time spent in each calibration state", ["step"],
                                      buckets=_STEP_BUCKETS, registry=r)
        self.robot_seconds = Counter("wocfd_robot_time_seconds",
                                     "Robot motion time of finished runs", ["verb"], registry=r)
        self.uncertainty_mm = Gauge("wocfd_uncertainty_mm",
                                    "95 % position bound of the current frame", ["work_object"],
                                    registry=r)
        self.uncertainty_deg = Gauge("wocfd_uncertainty_deg",
                                     "95 % orientation bound of the current frame",
                                     ["work_object"], registry=r)
        self.drift_mm = Gauge("wocfd_verify_drift_mm", "Position drift found by the last VERIFY",
                              ["work_object"], registry=r)
        self.drift_deg = Gauge("wocfd_verify_drift_deg",
                               "Orientation drift found by the last VERIFY", ["work_object"],
                               registry=r)
        self.verify_passed = Gauge("wocfd_verify_passed", "1 when the last VERIFY passed",
                                   ["work_object"], registry=r)
        self.device_ready = Gauge("wocfd_device_ready", "1 when the device is connected and "
                                  "fault-free", ["device"], registry=r)
        self.busy = Gauge("wocfd_busy", "1 while a run is in progress", registry=r)

    def run_finished(self, record: Mapping[str, Any]) -> None:
        verb = str(record.get("verb") or "?")
        self.runs.labels(verb, str(record.get("outcome")), str(record.get("code") or "")).inc()
        wall = (record.get("timings") or {}).get("wall_s")
        if isinstance(wall, (int, float)):
            self.run_seconds.labels(verb).observe(wall)
        for step, seconds in step_durations(record).items():
            self.step_seconds.labels(step).observe(seconds)
        result = record.get("result") or {}
        stats = (result.get("calibration") or {}).get("stats") or {}
        if isinstance(stats.get("robot_time_s"), (int, float)):
            self.robot_seconds.labels(verb).inc(stats["robot_time_s"])
        verify = result.get("verify")
        wobj = str((record.get("work_object") or {}).get("id", ""))
        if verify and wobj:
            self.drift_mm.labels(wobj).set(verify["drift_mm"])
            self.drift_deg.labels(wobj).set(verify["drift_deg"])
            self.verify_passed.labels(wobj).set(1 if verify.get("passed") else 0)

    def set_result(self, wobj: int, details: Mapping[str, Any] | None) -> None:
        for gauge, key in ((self.uncertainty_mm, "uncertainty_mm"),
                           (self.uncertainty_deg, "uncertainty_deg")):
            value = (details or {}).get(key)
            if isinstance(value, (int, float)):
                gauge.labels(str(wobj)).set(value)

    def set_devices(self, robot_ready: bool, camera_ready: bool, busy: bool) -> None:
        self.device_ready.labels("robot").set(1 if robot_ready else 0)
        self.device_ready.labels("camera").set(1 if camera_ready else 0)
        self.busy.set(1 if busy else 0)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
