"""The HTTP API of ``wocfd serve`` (docs/http.md) against a simulated cell: every endpoint,
the token, CSRF, path traversal, oversized requests and the metrics."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import yaml
from daemonproc import DaemonProcess
from prometheus_client.parser import text_string_to_metric_families
from web_helpers import Http

from wocfd.calibration.machine import TRANSITIONS
from wocfd.config import parse_config
from wocfd.errors import ConfigError

TOKEN = "test-token-0123456789"
BEARER = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("web")
    daemon = DaemonProcess(workdir, "--sim", "--state-dir", str(workdir / "state"),
                           "--web-token", TOKEN).start()
    try:
        assert daemon.web_port, daemon.log
        yield daemon, Http(daemon.web_port)
    finally:
        assert daemon.stop() == 0


@pytest.fixture(scope="module")
def calibrated(cell):
    daemon, web = cell
    web.wait_status(lambda s: s["state"] in ("IDLE", "ERROR"))  # ERROR: the aborted run
    assert web.get("/api/v1/work-objects")["work_objects"][0]["current"] is None
    status, _, body = web.request("POST", "/api/v1/work-objects/1/calibrate", {"full": False},
                                  BEARER)
    assert status == 202, body
    run_id = json.loads(body)["run_id"]
    busy = web.request("POST", "/api/v1/work-objects/1/calibrate", {}, BEARER)
    assert busy[0] == 409 and json.loads(busy[2])["error"]["code"] == "04"  # one run at a time
    web.wait_status(lambda s: s["state"] == "DONE")
    verify = web.json("POST", "/api/v1/work-objects/1/verify", {}, BEARER, expect=202)
    web.wait_status(lambda s: s["state"] == "DONE" and s["run_id"] == verify["run_id"])
    return daemon, web, run_id, verify["run_id"]


def test_verify_with_nothing_to_verify_is_the_command_ports_refusal(cell):
    """Runs before anything calibrates this module's cell (``calibrated`` comes later)."""
    _, web = cell
    web.wait_status(lambda s: s["state"] == "IDLE")
    assert web.get("/api/v1/work-objects/1")["current"] is None
    refused = web.get_error("POST", "/api/v1/work-objects/1/verify", 409, headers=BEARER)
    assert refused["code"] == "06" and "no result" in refused["text"]


def test_an_abort_from_the_web_ends_the_run_as_aborted(cell):
    daemon, web = cell
    web.wait_status(lambda s: s["state"] in ("IDLE", "DONE", "ERROR"))
    run_id = web.json("POST", "/api/v1/work-objects/1/calibrate", {"full": True}, BEARER,
                      expect=202)["run_id"]
    web.wait_status(lambda s: s["state"] == "BUSY" and s["percent"] > 0)
    assert web.json("POST", "/api/v1/abort", {}, BEARER) == {"aborted": True}
    done = web.wait_status(lambda s: s["state"] == "ERROR")
    assert done["code"] == "12" and done["machine_state"] == "ABORTED"
    [newest] = web.get("/api/v1/runs?limit=1")["runs"]
    assert newest["run_id"] == run_id and newest["outcome"] == "ABORTED"
    assert "ABORT from the web (127.0.0.1, token)" in newest["message"]
    assert web.get("/api/v1/work-objects/1")["current"] is None  # nothing stored
    assert web.request("GET", "/api/v1/runs?limit=x")[0] == 400


def test_status_is_the_command_ports_status(cell):
    daemon, web = cell
    doc = web.wait_status(lambda s: s["state"] in ("IDLE", "ERROR"))
    assert doc["status_line"] == daemon.ask("STATUS")
    assert doc["devices"]["robot"]["ready"] and doc["actions"] is True
    diagram = web.get("/api/v1/machine")
    ids = {n["id"] for n in diagram["nodes"]}
    assert {"IDLE", "POINTS", "DONE", "FAILED", "ABORTED"} <= ids
    assert {(e["from"], e["event"], e["to"]) for e in diagram["edges"]} == \
        {(a.value, event.value, b.value) for (a, event), b in TRANSITIONS.items()}


def test_work_objects_give_the_command_ports_numbers(calibrated):
    daemon, web, run_id, _ = calibrated
    wobj = web.get("/api/v1/work-objects/1")
    current = wobj["current"]
    fields = daemon.ask("RESULT,1").split(",")[3:]
    assert [f"{v:.3f}" for v in current["xyz_mm"]] == fields[:3]
    assert [f"{v:.4f}" for v in current["rpy_deg"]] == fields[3:]
    pose = daemon.ask("POSE,1").strip("()").split(",")
    assert current["ur_pose_text"] == "p[" + ",".join(pose[1:]) + "]"
    assert current["run_id"] == run_id and current["uncertainty_mm"] > 0.0
    assert wobj["history"][0]["run_id"] == run_id
    drift = wobj["drift"]
    assert [p["kind"] for p in drift] == ["VERIFY"] and 0.0 <= drift[0]["drift_mm"] < 0.5
    assert web.get("/api/v1/work-objects")["work_objects"][0]["current"]["run_id"] == run_id
    assert web.get("/api/v1/work-objects/7", expect=404)["error"]["code"] == "03"


def test_runs_keep_each_image_raw_and_annotated(calibrated):
    _, web, run_id, verify_id = calibrated
    runs = web.get("/api/v1/runs")["runs"]
    assert [r["run_id"] for r in runs[:2]] == [verify_id, run_id]
    assert runs[0]["origin"].startswith("web (127.0.0.1, token)")
    assert runs[0]["passed"] is True
    run = web.get(f"/api/v1/runs/{run_id}")
    assert run["outcome"] == "DONE" and run["transitions"][0]["from"] == "IDLE"
    assert run["moves"] and run["frame"]["xyz_mm"] == web.get(
        "/api/v1/work-objects/1")["current"]["xyz_mm"]
    image = run["images"][0]
    status, headers, raw = web.request("GET", image["raw_url"])
    assert status == 200 and headers["Content-Type"] == "image/png"
    status, _, annotated = web.request("GET", image["annotated_url"])
    assert status == 200
    raw_img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    drawn = cv2.imdecode(np.frombuffer(annotated, np.uint8), cv2.IMREAD_UNCHANGED)
    assert raw_img.ndim == 2 and drawn.shape == raw_img.shape + (3,)
    assert web.request("GET", f"/api/v1/runs/{run_id}/images/0")[0] == 404
    assert web.request("GET", f"/api/v1/runs/{run_id}/images/9999")[0] == 404
    assert web.request("GET", f"{image['raw_url'].split('?')[0]}?kind=other")[0] == 400


def test_the_live_view_sends_frames_with_the_cusp(cell):
    _, web = cell
    status, headers, data = web.request("GET", "/api/v1/camera/frame?after=0")
    assert status == 200 and headers["Content-Type"] == "image/jpeg"
    meta = json.loads(headers["X-Wocfd-Frame"])
    assert meta["detection"] is not None and meta["focus"] > 0.0
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[:2] == (meta["height"], meta["width"])
    newer = json.loads(web.request("GET", f"/api/v1/camera/frame?after={meta['seq']}")[1]
                       ["X-Wocfd-Frame"])
    assert newer["seq"] > meta["seq"]
    assert web.request("GET", "/api/v1/camera/frame?after=-1")[0] == 400


def test_actions_need_the_token(cell):
    daemon, web = cell
    for headers in ({}, {"Authorization": "Bearer wrong-token-xxxxxxx"},
                    {"Authorization": f"Basic {TOKEN}"}):
        for path in ("/api/v1/work-objects/1/calibrate", "/api/v1/work-objects/1/verify",
                     "/api/v1/abort"):
            status, hdrs, body = web.request("POST", path, {}, headers)
            assert status == 401, (path, headers, body)
            assert hdrs["WWW-Authenticate"] == "Bearer"
    assert web.json("POST", "/api/v1/abort", {}, BEARER) == {"aborted": False}
    assert "ABORT from the web (127.0.0.1, token)" in daemon.log


def test_a_session_needs_its_csrf_token_and_this_origin(cell):
    _, web = cell
    page = Http(web.port)
    assert page.get("/api/v1/session") == {"actions": True, "signed_in": False, "csrf": None}
    assert page.request("POST", "/api/v1/session", {"token": "wrong-token-xxxxx"})[0] == 401
    assert "wocfd_session" not in page.cookies
    status, headers, body = page.request("POST", "/api/v1/session", {"token": TOKEN})
    assert status == 200 and "HttpOnly" in headers["Set-Cookie"]
    assert "SameSite=Strict" in headers["Set-Cookie"]
    csrf = json.loads(body)["csrf"]
    assert page.get("/api/v1/session")["csrf"] == csrf
    own = f"http://127.0.0.1:{web.port}"
    assert page.request("POST", "/api/v1/abort", {})[0] == 403               # no CSRF token
    assert page.request("POST", "/api/v1/abort", {}, {"X-CSRF-Token": "x" * 43})[0] == 403
    assert page.request("POST", "/api/v1/abort", {}, {"X-CSRF-Token": csrf,
                                                      "Origin": "http://evil.example"})[0] == 403
    assert page.request("POST", "/api/v1/abort", {}, {"X-CSRF-Token": csrf,
                                                      "Sec-Fetch-Site": "cross-site"})[0] == 403
    assert page.request("POST", "/api/v1/abort", {}, {"X-CSRF-Token": csrf,
                                                      "Origin": own})[0] == 200
    assert page.request("DELETE", "/api/v1/session")[0] == 200
    page.cookies.clear()
    assert page.request("POST", "/api/v1/abort", {}, {"X-CSRF-Token": csrf})[0] == 401


@pytest.mark.parametrize("path", [
    "/api/v1/runs/..%2F..%2F..%2Fetc%2Fpasswd",
    "/api/v1/runs/../../etc/passwd",
    "/static/../../../../etc/passwd",
    "/static/..%2F..%2Fapp.py",
    "/static/app.py",
    "/api/v1/runs/%2E%2E/images/1",
    "/api/v1/work-objects/..%2F1",
    "/etc/passwd",
])
def test_paths_outside_the_api_are_404(cell, path):
    _, web = cell
    status, _, body = web.request("GET", path)
    assert status == 404, (path, body[:200])
    assert b"root:" not in body


def test_oversized_requests_are_refused(cell):
    _, web = cell
    status, _, body = web.request("POST", "/api/v1/abort", b"{" + b" " * 100_000 + b"}",
                                  {**BEARER, "Content-Type": "application/json"})
    assert status == 413, body
    assert web.request("GET", "/api/v1/runs?x=" + "a" * 20_000)[0] in (400, 414)
    assert web.request("GET", "/api/v1/status", headers={"X-Big": "b" * 20_000})[0] in (400, 431)
    assert web.request("POST", "/api/v1/work-objects/1/calibrate", b"[1]",
                       {**BEARER, "Content-Type": "application/json"})[0] == 400


def test_no_cors_and_a_content_security_policy(cell):
    _, web = cell
    for path in ("/status", "/api/v1/status", "/static/app.js", "/metrics"):
        status, headers, _ = web.request("GET", path, headers={"Origin": "http://evil.example"})
        assert status == 200
        assert "Access-Control-Allow-Origin" not in headers
        assert "script-src 'self'" in headers["Content-Security-Policy"]
        assert headers["X-Content-Type-Options"] == "nosniff"
    status, headers, _ = web.request("OPTIONS", "/api/v1/abort", headers={
        "Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})
    assert status == 405 and "Access-Control-Allow-Origin" not in headers


@pytest.mark.parametrize("path", ["/status", "/api/v1/status", "/api/v1/runs", "/metrics",
                                  "/api/v1/camera/frame"])
def test_a_request_for_another_host_name_is_refused(cell, path):
    """DNS rebinding: a page on another site whose name resolves to 127.0.0.1 reaches this
    port with its own name in Host; it gets nothing, not even the status."""
    _, web = cell
    for host in ("rebind.attacker.example", f"rebind.attacker.example:{web.port}",
                 "localhost.attacker.example", "127.0.0.1.nip.io"):
        status, headers, body = web.request("GET", path, headers={"Host": host})
        assert status == 403 and b"web.hosts" in body, (host, body[:200])
        assert "script-src 'self'" in headers["Content-Security-Policy"]


def test_an_action_for_another_host_name_is_refused_and_not_run(cell):
    daemon, web = cell
    web.wait_status(lambda s: s["state"] != "BUSY")
    status, _, body = web.request("POST", "/api/v1/work-objects/1/calibrate", {},
                                  {**BEARER, "Host": "rebind.attacker.example"})
    assert status == 403 and b"web.hosts" in body
    assert daemon.ask("STATUS") != "OK,STATUS,BUSY,CAL,1"
    assert "Host 'rebind.attacker.example' is not this page's name" in daemon.log


def test_localhost_and_the_loopback_addresses_are_this_pages_names(cell):
    _, web = cell
    for host in (f"127.0.0.1:{web.port}", f"localhost:{web.port}", "LOCALHOST.", "[::1]",
                 f"[::1]:{web.port}"):
        assert web.request("GET", "/api/v1/status", headers={"Host": host})[0] == 200, host
    assert web.request("GET", "/api/v1/status", headers={"Host": ""})[0] in (400, 403)


def test_every_page_is_served(cell):
    _, web = cell
    for path in ("/", "/camera", "/status", "/work-objects", "/work-objects/1", "/runs",
                 "/runs/x"):
        status, headers, body = web.request("GET", path)
        assert status == 200 and headers["Content-Type"].startswith("text/html")
        assert b'<script src="/static/app.js"' in body and b"<script>" not in body


def test_metrics_parse_with_prometheus_clients_parser(calibrated):
    _, web, _, _ = calibrated
    status, headers, body = web.request("GET", "/metrics")
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    families = {f.name: f for f in text_string_to_metric_families(body.decode())}
    runs = {(s.labels["verb"], s.labels["outcome"]): s.value
            for s in families["wocfd_runs"].samples if s.name == "wocfd_runs_total"}
    assert runs[("CAL", "DONE")] == 1.0 and runs[("VERIFY", "DONE")] == 1.0
    steps = {s.labels["step"] for s in families["wocfd_step_duration_seconds"].samples}
    assert "POINTS" in steps
    robot = [s for s in families["wocfd_robot_time_seconds"].samples
             if s.name == "wocfd_robot_time_seconds_total" and s.labels["verb"] == "CAL"]
    assert robot[0].value > 0.0
    gauge = {f: {s.labels.get("work_object", s.labels.get("device")): s.value
                 for s in families[f].samples}
             for f in ("wocfd_uncertainty_mm", "wocfd_verify_drift_mm", "wocfd_device_ready")}
    assert 0.0 < gauge["wocfd_uncertainty_mm"]["1"] < 1.0
    assert math.isfinite(gauge["wocfd_verify_drift_mm"]["1"])
    assert gauge["wocfd_device_ready"] == {"robot": 1.0, "camera": 1.0}


def test_the_status_stream_sends_server_sent_events(cell):
    import http.client
    _, web = cell
    conn = http.client.HTTPConnection("127.0.0.1", web.port, timeout=10)
    try:
        conn.request("GET", "/api/v1/events")
        response = conn.getresponse()
        assert response.status == 200
        assert response.headers["Content-Type"].startswith("text/event-stream")
        assert response.readline() == b"event: status\n"
        data = response.readline()
        assert data.startswith(b"data: ") and json.loads(data[6:])["state"]
    finally:
        conn.close()


def test_event_streams_and_waiting_live_view_requests_are_bounded(cell):
    """A runaway page (or a script) holding streams and long polls open gets 503 beyond the
    caps, and the daemon keeps answering; closing them frees the places again."""
    import http.client
    import time

    from wocfd.web.app import MAX_EVENT_STREAMS, MAX_FRAME_WAITERS
    _, web = cell

    def connect():
        return http.client.HTTPConnection("127.0.0.1", web.port, timeout=10)

    def error_of(status, body) -> dict:
        return {"status": status, **json.loads(body or b"{}").get("error", {})}

    # event streams: open one after another until one is refused (earlier tests' streams may
    # still hold a place for up to a second)
    held, refused = [], None
    try:
        for _ in range(MAX_EVENT_STREAMS + 1):
            conn = connect()
            conn.request("GET", "/api/v1/events")
            response = conn.getresponse()
            if response.status != 200:
                refused = error_of(response.status, response.read())
                conn.close()
                break
            held.append(conn)
        assert refused is not None and len(held) <= MAX_EVENT_STREAMS
        assert refused["status"] == 503 and str(MAX_EVENT_STREAMS) in refused["text"]
        assert web.get("/api/v1/status")["state"]  # the rest of the page still answers
    finally:
        for conn in held:
            conn.close()

    # live-view requests waiting for a frame that does not come (each waits up to 3 s)
    held = []
    try:
        for _ in range(MAX_FRAME_WAITERS):
            conn = connect()
            conn.request("GET", "/api/v1/camera/frame?after=999999999")
            held.append(conn)
        deadline = time.monotonic() + 2.0  # the held requests reach the handler in turn
        while True:
            refused = error_of(*web.request("GET", "/api/v1/camera/frame?after=999999999")[::2])
            if refused["status"] != 200 or time.monotonic() > deadline:
                break
        assert refused["status"] == 503 and str(MAX_FRAME_WAITERS) in refused["text"]
    finally:
        for conn in held:
            conn.close()

    # both kinds of places come free again
    deadline = time.monotonic() + 10.0
    while web.request("GET", "/api/v1/camera/frame?after=0")[0] == 503:
        assert time.monotonic() < deadline, "the live view's places were not freed"
        time.sleep(0.2)
    deadline = time.monotonic() + 10.0
    while True:
        conn = connect()
        try:
            conn.request("GET", "/api/v1/events")
            if conn.getresponse().status == 200:
                break
        finally:
            conn.close()
        assert time.monotonic() < deadline, "the event streams' places were not freed"
        time.sleep(0.2)


def test_a_read_only_page_behind_the_allowlist(tmp_path):
    config = {"robot": {"driver": "sim", "world": "ro"}, "camera": {"driver": "sim", "world": "ro"},
              "work_objects": [{"id": 1, "name": "part",
                                "nominal": {"xyz": [490.0, 70.0, 90.0], "rpy_deg": [180, 0, -36]},
                                "points": {"origin": {"name": "o", "xyz": [0, 0, 0]},
                                           "x_axis": {"name": "x", "xyz": [180, 0, 0]},
                                           "xy_plane": {"name": "y", "xyz": [0, 120, 0]}}}],
              "state_dir": str(tmp_path / "state"),
              "server": {"allow": ["127.0.0.2/32"]}, "web": {"hosts": ["cell-7.plant.example"]}}
    path = tmp_path / "wocfd.yaml"
    path.write_text(yaml.safe_dump(config))
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        assert daemon.web_port
        assert Http(daemon.web_port).request("GET", "/api/v1/status")[0] == 403
        allowed = Http(daemon.web_port, source="127.0.0.2")
        assert allowed.get("/api/v1/status")["actions"] is False
        status, _, body = allowed.request("POST", "/api/v1/abort", {}, BEARER)
        assert status == 403 and b"read-only" in body
        assert allowed.request("POST", "/api/v1/session", {"token": TOKEN})[0] == 403
        named = {"Host": f"Cell-7.plant.example:{daemon.web_port}"}  # web.hosts
        assert allowed.request("GET", "/api/v1/status", headers=named)[0] == 200
        assert allowed.request("GET", "/api/v1/status",
                               headers={"Host": "cell-8.plant.example"})[0] == 403
        assert "refused 127.0.0.1: not in the allowed networks" in daemon.log
    finally:
        assert daemon.stop() == 0


def test_actions_on_a_public_address_need_a_token():
    base = {"robot": {"driver": "sim"}, "camera": {"driver": "sim"},
            "work_objects": [{"id": 1, "name": "p",
                              "nominal": {"xyz": [0, 0, 0], "rpy_deg": [0, 0, 0]},
                              "points": {"origin": {"name": "o", "xyz": [0, 0, 0]},
                                         "x_axis": {"name": "x", "xyz": [1, 0, 0]},
                                         "xy_plane": {"name": "y", "xyz": [0, 1, 0]}}}]}
    with pytest.raises(ConfigError, match="web.token.*not a loopback address"):
        parse_config({**base, "web": {"bind": "0.0.0.0"}}, "cell.yaml")
    assert parse_config({**base, "web": {"bind": "0.0.0.0", "actions": False}}, "c").web.bind
    assert parse_config({**base, "web": {"bind": "0.0.0.0", "token": TOKEN}}, "c").web.token
    with pytest.raises(ConfigError, match="web.token"):
        parse_config({**base, "web": {"token": "short"}}, "cell.yaml")
    assert parse_config({**base, "web": {"hosts": ["cell-7.plant.example"]}},
                        "c").web.hosts == ("cell-7.plant.example",)
    for bad in (["http://cell-7"], ["cell-7:8020"], "cell-7", [""]):
        with pytest.raises(ConfigError, match="web.hosts"):
            parse_config({**base, "web": {"hosts": bad}}, "cell.yaml")


def test_the_diagram_lays_out_a_table_with_a_loop():
    from wocfd.calibration.machine import CalState
    from wocfd.web.views import machine_diagram

    diagram = machine_diagram()   # TRANSITIONS loops back from CAMERA_CHECK
    placed = {n["id"]: (n["col"], n["row"]) for n in diagram["nodes"]}
    assert set(placed) == {s.value for s in CalState}
    assert len(set(placed.values())) == len(placed)          # no two boxes on one place
    assert placed["IDLE"] == (0, 0) and placed["DONE"][0] == diagram["columns"] - 1
