"""The aiohttp application: routes, authorisation, the live view's frames and the status stream.

Why aiohttp: an asyncio HTTP server that runs on the daemon's own event loop beside the command
port (no second thread or process), with streaming responses for server-sent events, request
size limits and middlewares, maintained for a decade and packaged in Debian. The page is plain
HTML, CSS and JavaScript from ``static/`` (no build step, no CDN).

Every read goes through the daemon (its :class:`~wocfd.server.Backend` methods and its store)
and every action through ``Daemon.start_job``/``abort``, the same calls the command port makes,
so the rules (one run at a time, VERIFY needs a result, the error codes) are the command port's.
Store reads run in a thread so that a slow disk never delays STATUS on the command port.

Security (docs/http.md): the command port's client allowlist applies; actions need the token,
as ``Authorization: Bearer`` or a session cookie that the page gets for the token, and then
every POST must carry the session's CSRF token and come from this origin; no CORS headers; a
strict Content-Security-Policy; runs and images only by id and index; bounded request sizes.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import re
import secrets
import time
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from ..errors import CommandError, ErrorCode, StoreError
from ..server import parse_wobj, peer_allowed
from . import views
from .metrics import CONTENT_TYPE, CellMetrics

log = logging.getLogger(__name__)

API = "/api/v1"
#: the largest request body accepted (JSON actions are tiny)
MAX_BODY = 16 * 1024
#: a live-view client waits this long for a new frame
FRAME_WAIT_S = 3.0
#: while someone watched the live view this recently, each frame asks for the next one (the
#: worker paces them, preview.MIN_PERIOD_S); a stalled stream is asked again after FRAME_RETRY_S
FRAME_WATCH_S = 1.0
FRAME_RETRY_S = 0.5
MAX_EVENT_STREAMS = 32
#: live-view requests waiting for a frame at once (each page has one; more is a runaway client)
MAX_FRAME_WAITERS = 32
MAX_SESSIONS = 64
SESSION_S = 12 * 3600.0
_RUN_ID = re.compile(r"[A-Za-z0-9_.-]{1,120}")
_FILE = re.compile(r"[A-Za-z0-9_.-]{1,120}\.png")
STATIC = {"app.js": "text/javascript", "style.css": "text/css", "index.html": "text/html"}
PAGES = ("/", "/camera", "/status", "/work-objects", "/work-objects/{wobj}", "/runs",
         "/runs/{run_id}")
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; "
       "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
#: HTTP status of a refusal with the command port's code (others: 400)
_HTTP_STATUS = {ErrorCode.WRONG_ARGUMENT_COUNT: 400, ErrorCode.INVALID_ARGUMENT: 400,
                ErrorCode.BUSY: 409, ErrorCode.NOT_READY: 503, ErrorCode.NO_RESULT: 409,
                ErrorCode.STORE_UNREADABLE: 500, ErrorCode.INTERNAL: 500}


def host_allowed(host: str | None, bind: str, names=()) -> bool:
    """Whether a request's ``Host`` header names this page: ``localhost``, the bind address,
    a loopback address (any address when bound to all of them), or one of ``names``
    (``web.hosts``); a port is ignored. Anything else is refused: a page on another site
    whose DNS name an attacker points at 127.0.0.1 (DNS rebinding) sends its own name."""
    if not host:
        return False
    if host.startswith("["):  # [v6]:port
        name, bracket, rest = host[1:].partition("]")
        if not bracket or (rest and not (rest[0] == ":" and rest[1:].isdigit())):
            return False
    else:
        name, colon, port = host.rpartition(":")
        if not colon:
            name = port
        elif not port.isdigit() or ":" in name:
            return False
    name = name.lower().removesuffix(".")
    try:
        address = ipaddress.ip_address(name)
    except ValueError:
        return name == "localhost" or name in {n.lower().removesuffix(".") for n in names}
    bound = ipaddress.ip_address(bind)
    return address == bound or address.is_loopback or bound.is_unspecified


def error_response(status: int, text: str, code: str | None = None) -> web.Response:
    return web.json_response({"error": {"status": status, "code": code, "text": text}},
                             status=status)


class WebFace:
    """The web face of one daemon: start it on the daemon's loop, close it at shutdown."""

    def __init__(self, daemon):
        self.daemon = daemon
        self.cfg = daemon.config.web
        self.metrics = CellMetrics()
        self.runner: web.AppRunner | None = None
        self.address: tuple[str, int] | None = None
        self._sessions: dict[str, tuple[str, float]] = {}   # id -> (csrf token, expiry)
        self._frame: dict[str, Any] | None = None
        self._frame_seq = 0
        self._frame_asked = 0.0
        self._watched_until = 0.0
        #: resolved (and replaced) when the status may have changed / a live frame arrived
        self._status_tick: asyncio.Future | None = None
        self._frame_tick: asyncio.Future | None = None
        self._streams: set[asyncio.Task] = set()
        self._frame_waiters = 0
        self._summaries: dict[str, dict[str, Any]] = {}
        self._refused_hosts: set[str | None] = set()
        self._static = {name: (resources.files(__package__) / "static" / name).read_bytes()
                        for name in STATIC}

    # lifecycle ------------------------------------------------------------------------------
    def build_app(self) -> web.Application:
        app = web.Application(client_max_size=MAX_BODY,
                              middlewares=[self._headers, self._guard])
        r = app.router
        for page in PAGES:
            r.add_get(page, self.page)
        r.add_get("/static/{name}", self.static)
        r.add_get("/metrics", self.metrics_page)
        r.add_get(f"{API}/status", self.status)
        r.add_get(f"{API}/events", self.events)
        r.add_get(f"{API}/machine", self.machine)
        r.add_get(f"{API}/camera/frame", self.camera_frame)
        r.add_get(f"{API}/work-objects", self.work_objects)
        r.add_get(f"{API}/work-objects/{{wobj}}", self.work_object)
        r.add_post(f"{API}/work-objects/{{wobj}}/calibrate", self.calibrate)
        r.add_post(f"{API}/work-objects/{{wobj}}/verify", self.verify)
        r.add_post(f"{API}/abort", self.abort)
        r.add_get(f"{API}/runs", self.runs)
        r.add_get(f"{API}/runs/{{run_id}}", self.run)
        r.add_get(f"{API}/runs/{{run_id}}/images/{{n}}", self.run_image)
        r.add_get(f"{API}/session", self.session_get)
        r.add_post(f"{API}/session", self.session_post)
        r.add_delete(f"{API}/session", self.session_delete)
        return app

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._status_tick, self._frame_tick = loop.create_future(), loop.create_future()
        self.daemon.listeners.append(self._on_daemon)
        self.runner = web.AppRunner(self.build_app(), access_log=None, shutdown_timeout=1.0)
        await self.runner.setup()
        site = web.TCPSite(self.runner, self.cfg.bind, self.cfg.port, reuse_address=True)
        try:
            await site.start()
        except OSError:
            await self.close()
            raise
        self.address = self.runner.addresses[0][:2]
        mode = ("actions with the token" if self.cfg.actions and self.cfg.token else
                "read-only" + ("" if self.cfg.actions else " (web.actions: false)") +
                ("" if self.cfg.token or not self.cfg.actions else " (no web.token set)"))
        log.info("web page on http://%s:%d/ (%s)", *self.address, mode)
        loop.run_in_executor(None, self._seed_metrics)

    async def close(self) -> None:
        if self._on_daemon in self.daemon.listeners:
            self.daemon.listeners.remove(self._on_daemon)
        for task in list(self._streams):
            task.cancel()
        if self.runner is not None:
            await self.runner.cleanup()

    # the daemon's messages ------------------------------------------------------------------
    def _on_daemon(self, kind: str, body) -> None:
        loop = asyncio.get_running_loop()
        if kind == "frame":  # wakes the frame waiters only: a frame changes no status
            self._frame_seq += 1
            self._frame = {**body, "seq": self._frame_seq}
            if time.monotonic() < self._watched_until:  # keep the frames coming
                self._ask_frame()
            tick, self._frame_tick = self._frame_tick, loop.create_future()
        else:
            if kind == "job_finished":
                loop.run_in_executor(None, self._count_run, body.run_id, body.wobj)
            tick, self._status_tick = self._status_tick, loop.create_future()
        if tick is not None and not tick.done():
            tick.set_result(None)

    def _count_run(self, run_id: str, wobj: int) -> None:
        try:
            self.metrics.run_finished(self.daemon.store.read_audit(run_id))
        except (StoreError, OSError) as err:
            log.warning("metrics: run %s: %s", run_id, err)
        self._seed_result(wobj)

    def _seed_result(self, wobj: int) -> None:
        try:
            current = self.daemon.store.current(wobj)
        except (StoreError, OSError):
            return
        if current is not None:
            self.metrics.set_result(wobj, current.details)

    def _seed_metrics(self) -> None:
        for wobj in list(self.daemon.work_object_ids()):
            self._seed_result(wobj)

    # middlewares ----------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler):
        peer = request.remote or ""
        if not peer_allowed(peer, self.daemon.config.server.networks):
            log.warning("web: refused %s: not in the allowed networks", peer)
            return error_response(403, "your address is not in server.allow")
        host = request.headers.get("Host")
        if not host_allowed(host, self.cfg.bind, self.cfg.hosts):
            if len(self._refused_hosts) < 32 and host not in self._refused_hosts:
                self._refused_hosts.add(host)  # logged once each: a hostile page may retry
                log.warning("web: refused %s: Host %r is not this page's name (web.hosts)",
                            peer, host)
            return error_response(403, f"Host {host!r} is not a name of this page; "
                                       "add it to web.hosts in the configuration")
        if request.method == "OPTIONS":  # no CORS: there is no pre-flight to pass
            return error_response(405, "no cross-origin requests")
        try:
            return await handler(request)
        except ApiError as err:
            response = error_response(err.status, err.text, err.code)
            if err.status == 401:
                response.headers["WWW-Authenticate"] = "Bearer"
            return response
        except web.HTTPException as exc:
            if exc.status == 413:
                return error_response(413, f"request body larger than {MAX_BODY} bytes")
            if exc.status in (404, 405):
                return error_response(exc.status, exc.reason)
            raise
        except CommandError as err:
            return error_response(_HTTP_STATUS.get(err.code, 400), err.text, str(err.code))
        except StoreError as err:
            log.error("web: %s %s: %s", request.method, request.path, err)
            return error_response(500, "stored data unreadable; see the log",
                                  str(ErrorCode.STORE_UNREADABLE))

    @web.middleware
    async def _headers(self, request: web.Request, handler):
        response = await handler(request)
        response.headers["Content-Security-Policy"] = CSP
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["Cross-Origin-Resource-Policy"] = "same-origin"
        response.headers.setdefault("Cache-Control", "no-store")
        return response

    # authorisation --------------------------------------------------------------------------
    def _origin_ok(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return False
        return request.headers.get("Sec-Fetch-Site", "same-origin") in ("same-origin", "none")

    def _session(self, request: web.Request) -> tuple[str, str] | None:
        sid = request.cookies.get("wocfd_session", "")
        entry = self._sessions.get(sid)
        if entry is None:
            return None
        if entry[1] < time.monotonic():
            self._sessions.pop(sid, None)
            return None
        return sid, entry[0]

    def _authorize(self, request: web.Request) -> str:
        """Who may act: ``"token"`` or ``"session"``.

        :raises ApiError: 401 or 403
        """
        if not (self.cfg.actions and self.cfg.token):
            raise _http(403, "read-only: the web page has no token configured (web.token)")
        header = request.headers.get("Authorization", "")
        if header:
            scheme, _, given = header.partition(" ")
            if scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(),
                                                                  self.cfg.token.encode()):
                return "token"
            raise _http(401, "wrong token")
        session = self._session(request)
        if session is None:
            raise _http(401, "the token is needed (Authorization: Bearer, or sign in on the page)")
        csrf = request.headers.get("X-CSRF-Token", "")
        if not hmac.compare_digest(csrf.encode(), session[1].encode()) or \
                not self._origin_ok(request):
            raise _http(403, "CSRF check failed: the request did not come from this page")
        return "session"

    async def session_get(self, request: web.Request) -> web.Response:
        session = self._session(request)
        return web.json_response({"actions": bool(self.cfg.actions and self.cfg.token),
                                  "signed_in": session is not None,
                                  "csrf": session[1] if session else None})

    async def session_post(self, request: web.Request) -> web.Response:
        if not (self.cfg.actions and self.cfg.token):
            raise _http(403, "read-only: the web page has no token configured (web.token)")
        if not self._origin_ok(request):
            raise _http(403, "CSRF check failed: the request did not come from this page")
        body = await _json_body(request)
        given = str(body.get("token", ""))
        if not hmac.compare_digest(given.encode(), self.cfg.token.encode()):
            log.warning("web: wrong token from %s", request.remote)
            await asyncio.sleep(0.5)  # makes guessing slow
            raise _http(401, "wrong token")
        now = time.monotonic()
        for sid, (_, expiry) in list(self._sessions.items()):
            if expiry < now:
                del self._sessions[sid]
        while len(self._sessions) >= MAX_SESSIONS:
            self._sessions.pop(next(iter(self._sessions)))
        sid, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
        self._sessions[sid] = (csrf, now + SESSION_S)
        log.info("web: %s signed in", request.remote)
        response = web.json_response({"actions": True, "signed_in": True, "csrf": csrf})
        response.set_cookie("wocfd_session", sid, httponly=True, samesite="Strict", path="/",
                            max_age=int(SESSION_S))
        return response

    async def session_delete(self, request: web.Request) -> web.Response:
        session = self._session(request)
        if session is not None:
            self._sessions.pop(session[0], None)
        response = web.json_response({"signed_in": False})
        response.del_cookie("wocfd_session", path="/")
        return response

    # pages ----------------------------------------------------------------------------------
    async def page(self, request: web.Request) -> web.Response:
        return web.Response(body=self._static["index.html"], content_type="text/html",
                            charset="utf-8")

    async def static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC or name == "index.html":
            raise _http(404, "no such file")
        return web.Response(body=self._static[name], content_type=STATIC[name],
                            charset="utf-8", headers={"Cache-Control": "no-cache"})

    async def metrics_page(self, request: web.Request) -> web.Response:
        d = self.daemon
        self.metrics.set_devices(not d.robot_error, not d.camera_error, d._job is not None)
        return web.Response(body=self.metrics.exposition(),
                            headers={"Content-Type": CONTENT_TYPE})

    # status ---------------------------------------------------------------------------------
    def status_doc(self) -> dict[str, Any]:
        d = self.daemon
        job = d._job
        return views.status_doc(d.status(), robot_error=d.robot_error,
                                camera_error=d.camera_error,
                                web_actions=bool(self.cfg.actions and self.cfg.token),
                                run_id=job.run_id if job is not None else
                                (d._last.run_id if d._last is not None else ""))

    async def status(self, request: web.Request) -> web.Response:
        return web.json_response(self.status_doc())

    async def machine(self, request: web.Request) -> web.Response:
        return web.json_response(views.machine_diagram(),
                                 headers={"Cache-Control": "max-age=3600"})

    async def events(self, request: web.Request) -> web.StreamResponse:
        """Server-sent events: ``status`` whenever it changes (checked at least every second),
        a comment line every 15 s so that proxies keep the stream open."""
        if len(self._streams) >= MAX_EVENT_STREAMS:
            raise _http(503, f"more than {MAX_EVENT_STREAMS} status streams open")
        response = web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                               "Cache-Control": "no-store"})
        await response.prepare(request)
        task = asyncio.current_task()
        self._streams.add(task)
        last, quiet = None, time.monotonic()
        try:
            while True:
                doc = json.dumps(self.status_doc())
                if doc != last:
                    await response.write(f"event: status\ndata: {doc}\n\n".encode())
                    last, quiet = doc, time.monotonic()
                elif time.monotonic() - quiet > 15.0:
                    await response.write(b": keep-alive\n\n")
                    quiet = time.monotonic()
                try:
                    await asyncio.wait_for(asyncio.shield(self._status_tick), 1.0)
                except TimeoutError:
                    pass
                if request.transport is None or request.transport.is_closing():
                    break       # the page went away: free its place now, not at the next write
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._streams.discard(task)
        return response

    # the live view --------------------------------------------------------------------------
    async def camera_frame(self, request: web.Request) -> web.Response:
        """The newest live-view frame after ``?after=SEQ`` (JPEG, cusp and centre drawn); its
        numbers in the ``X-Wocfd-Frame`` header (JSON). Waits up to 3 s for a new one."""
        after = request.query.get("after", "0")
        if not after.isdigit() or len(after) > 12:
            raise CommandError(ErrorCode.INVALID_ARGUMENT, "after must be a frame number")
        if self._frame_waiters >= MAX_FRAME_WAITERS:
            raise _http(503, f"more than {MAX_FRAME_WAITERS} live-view requests waiting")
        self._frame_waiters += 1
        try:
            frame = await self._next_frame(int(after))
        finally:
            self._frame_waiters -= 1
        if frame is None or not frame.get("jpeg"):
            why = (frame or {}).get("error") or self.daemon.camera_error or "no frame"
            raise CommandError(ErrorCode.NOT_READY, f"camera not ready: {why}")
        meta = {k: v for k, v in frame.items() if k != "jpeg"}
        return web.Response(body=frame["jpeg"], content_type="image/jpeg",
                            headers={"X-Wocfd-Frame": json.dumps(meta)})

    def _ask_frame(self) -> None:
        self._frame_asked = time.monotonic()
        self.daemon.request_frame()

    async def _next_frame(self, after: int) -> dict[str, Any] | None:
        start = time.monotonic()
        self._watched_until = start + FRAME_WATCH_S
        deadline = start + FRAME_WAIT_S
        while True:
            frame = self._frame
            if frame is not None and frame["seq"] > after:
                return frame
            now = time.monotonic()
            if now >= deadline:
                return frame
            if now - self._frame_asked >= FRAME_RETRY_S:
                self._ask_frame()
            wait = min(deadline, self._frame_asked + FRAME_RETRY_S) - now
            try:
                await asyncio.wait_for(asyncio.shield(self._frame_tick), max(wait, 0.01))
            except TimeoutError:
                pass

    # work objects ---------------------------------------------------------------------------
    def _wobj(self, request: web.Request) -> int:
        try:
            return parse_wobj(request.match_info["wobj"], self.daemon.work_object_ids())
        except CommandError as err:
            raise _http(404, err.text, str(err.code)) from None

    async def work_objects(self, request: web.Request) -> web.Response:
        def read():
            out = []
            for wobj in sorted(self.daemon.work_object_ids()):
                spec = self.daemon.config.work_objects[wobj]
                try:
                    out.append(views.work_object_doc(spec, self.daemon.store.current(wobj)))
                except StoreError as err:
                    out.append(views.work_object_doc(spec, None, str(err)))
            return out
        return web.json_response({"work_objects": await _in_thread(read)})

    async def work_object(self, request: web.Request) -> web.Response:
        wobj = self._wobj(request)
        spec = self.daemon.config.work_objects[wobj]

        def read():
            store = self.daemon.store
            history = store.history(wobj)
            verifies = [s for s in self._run_summaries()
                        if s["verb"] == "VERIFY" and s["work_object"] == wobj
                        and s["outcome"] == "DONE"]
            doc = views.work_object_doc(spec, store.current(wobj))
            doc["history"] = [views.result_doc(h) for h in reversed(history)]
            doc["drift"] = views.drift_series(history, verifies)
            return doc
        return web.json_response(await _in_thread(read))

    # runs -----------------------------------------------------------------------------------
    def _run_summaries(self) -> list[dict[str, Any]]:
        """Every run, newest first; finished records do not change, so they are read once."""
        store = self.daemon.store
        runs = store.audit_runs()
        out = []
        for run_id in reversed(runs):
            summary = self._summaries.get(run_id)
            if summary is None:
                try:
                    summary = views.run_summary(store.read_audit(run_id))
                except (StoreError, OSError, FileNotFoundError) as err:
                    summary = {"run_id": run_id, "verb": None, "work_object": None,
                               "outcome": "UNREADABLE", "message": str(err)}
                if summary["outcome"] not in ("RUNNING", "UNREADABLE"):
                    self._summaries[run_id] = summary
            out.append(summary)
        for gone in set(self._summaries) - set(runs):
            del self._summaries[gone]
        return out

    def _record(self, run_id: str) -> dict[str, Any]:
        if not _RUN_ID.fullmatch(run_id) or run_id not in self.daemon.store.audit_runs():
            raise _http(404, "no such run")
        try:
            return self.daemon.store.read_audit(run_id)
        except FileNotFoundError:
            raise _http(404, "no such run") from None

    async def runs(self, request: web.Request) -> web.Response:
        limit = request.query.get("limit", "200")
        if not limit.isdigit():
            raise CommandError(ErrorCode.INVALID_ARGUMENT, "limit must be a number")
        summaries = await _in_thread(self._run_summaries)
        return web.json_response({"runs": summaries[:int(limit)]})

    async def run(self, request: web.Request) -> web.Response:
        run_id = request.match_info["run_id"]
        record = await _in_thread(self._record, run_id)
        return web.json_response(views.run_doc(record))

    async def run_image(self, request: web.Request) -> web.Response:
        run_id, n = request.match_info["run_id"], request.match_info["n"]
        kind = request.query.get("kind", "annotated")
        if kind not in ("raw", "annotated"):
            raise CommandError(ErrorCode.INVALID_ARGUMENT, "kind must be raw or annotated")

        def read() -> bytes:
            record = self._record(run_id)
            images = record.get("images") or []
            if not n.isdigit() or not 1 <= int(n) <= len(images):
                raise _http(404, "no such image")
            name = images[int(n) - 1].get("raw_file" if kind == "raw" else "file")
            if not isinstance(name, str) or not _FILE.fullmatch(name):
                raise _http(404, f"no {kind} image kept for image {n}")
            path = Path(self.daemon.store.root) / "audit" / run_id / name
            try:
                return path.read_bytes()
            except FileNotFoundError:
                raise _http(404, "image file missing") from None
        return web.Response(body=await _in_thread(read), content_type="image/png",
                            headers={"Cache-Control": "max-age=86400"})

    # actions --------------------------------------------------------------------------------
    async def calibrate(self, request: web.Request) -> web.Response:
        who = self._authorize(request)
        wobj = self._wobj(request)
        body = await _json_body(request)
        full = body.get("full", False)
        if not isinstance(full, bool):
            raise CommandError(ErrorCode.INVALID_ARGUMENT, "full must be true or false")
        return self._start(request, who, "CAL", wobj, full)

    async def verify(self, request: web.Request) -> web.Response:
        who = self._authorize(request)
        wobj = self._wobj(request)
        await _json_body(request)
        return self._start(request, who, "VERIFY", wobj, False)

    def _start(self, request: web.Request, who: str, verb: str, wobj: int,
               full: bool) -> web.Response:
        origin = f"web ({request.remote}, {who})"
        log.info("web: %s %s work object %d%s", request.remote, verb, wobj,
                 " FULL" if full else "")
        job = self.daemon.start_job(verb, wobj, full=full, origin=origin)
        return web.json_response({"run_id": job.run_id, "verb": verb, "work_object": wobj,
                                  "full": full}, status=202)

    async def abort(self, request: web.Request) -> web.Response:
        who = self._authorize(request)
        await _json_body(request)
        log.info("web: %s ABORT", request.remote)
        running = self.daemon.abort(f"ABORT from the web ({request.remote}, {who})")
        return web.json_response({"aborted": running})


class ApiError(Exception):
    """An error answer: HTTP ``status``, ``text`` and the command port's ``code`` if any."""

    def __init__(self, status: int, text: str, code: str | None = None):
        super().__init__(text)
        self.status, self.text, self.code = status, text, code


def _http(status: int, text: str, code: str | None = None) -> ApiError:
    return ApiError(status, text, code)


async def _json_body(request: web.Request) -> dict[str, Any]:
    """An optional JSON object body (bounded by the application's client_max_size)."""
    if not request.can_read_body:
        return {}
    raw = await request.read()
    if not raw.strip():
        return {}
    try:
        body = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CommandError(ErrorCode.INVALID_ARGUMENT, "the body must be a JSON object") from None
    if not isinstance(body, dict):
        raise CommandError(ErrorCode.INVALID_ARGUMENT, "the body must be a JSON object")
    return body


async def _in_thread(fn, *args):
    return await asyncio.get_running_loop().run_in_executor(None, fn, *args)
