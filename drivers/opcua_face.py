"""The OPC UA server face: wocfd as a vision system after OPC UA for Machine Vision
(OPC 40100-1) for MES and SCADA (address space, mapping and deviations: ``docs/opcua.md``).

asyncua's server runs on the daemon's event loop. Its address space holds a ``VisionSystem``
object with a ``VisionStateMachine`` (Preoperational / Error / Operational, with the automatic
mode's Ready / SingleExecution below Operational), methods to start a calibration or a
verification of a work object and to abort, the daemon's own status, and one result object
per configured work object (frame, uncertainty, residual, time; drift and verdict of the last
VERIFY). A loop copies the daemon's state into the variables every ``poll_s``; clients
subscribe to them to see state changes. The server runs in a thread of its own (see
:class:`OpcUaFace`).

Anonymous sessions may browse, read and subscribe; only a user listed in ``opcua.users``
(password checked against a PBKDF2 hash) may call methods. Methods go through the daemon's
:class:`~wocfd.faces.FaceBackend`, so the command port's rules hold: one run at a time, the
same error codes (the method's status code names the class, ``LastError`` the two-digit code
and its text), nothing moves without a call.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as _dt
import hashlib
import logging
import math
import socket
import threading

from asyncua import Server, ua
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.user_managers import UserManager

from wocfd import geometry
from wocfd.errors import CommandError, ErrorCode, StoreError
from wocfd.faces import Face, FaceBackend, OpcUaConfig, check_password

log = logging.getLogger(__name__)

NAMESPACE = "urn:wocfd:opcua:machinevision"

#: StateNumber values of OPC 40100-1 (VisionStateMachineType, VisionAutomaticModeStateMachineType)
PREOPERATIONAL, ERROR, OPERATIONAL = 1, 3, 4
READY, SINGLE_EXECUTION = 6, 7
STATE_NAMES = {PREOPERATIONAL: "Preoperational", ERROR: "Error", OPERATIONAL: "Operational",
               READY: "Ready", SINGLE_EXECUTION: "SingleExecution", 0: ""}

#: wocfd's two-digit error codes -> the OPC UA status code a failed method call returns
STATUS_OF_CODE = {ErrorCode.INVALID_ARGUMENT: ua.StatusCodes.BadInvalidArgument,
                  ErrorCode.BUSY: ua.StatusCodes.BadInvalidState,
                  ErrorCode.NOT_READY: ua.StatusCodes.BadResourceUnavailable,
                  ErrorCode.NO_RESULT: ua.StatusCodes.BadNoData,
                  ErrorCode.STORE_UNREADABLE: ua.StatusCodes.BadConfigurationError}


def vision_states(state: str, was_ready: bool) -> tuple[int, int]:
    """(VisionStateMachine state, automatic-mode sub-state) for a command-port STATUS state:
    NOTREADY is Preoperational until the devices were first ready, Error after that; IDLE,
    DONE and ERROR (the last run failed, the cell is ready) are Operational/Ready; BUSY is
    Operational/SingleExecution."""
    if state == "NOTREADY":
        return (ERROR if was_ready else PREOPERATIONAL), 0
    if state == "BUSY":
        return OPERATIONAL, SINGLE_EXECUTION
    return OPERATIONAL, READY


class _Users(UserManager):
    """Anonymous sessions are read-only users; named ones need the configured password."""

    def __init__(self, users: dict[str, str]):
        self.users = dict(users)
        self._verified: set[tuple[str, bytes]] = set()  # PBKDF2 is slow: check each pair once

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username is None:  # anonymous (X509 user tokens are not offered)
            return User(role=UserRole.Anonymous)
        if username not in self.users or password is None:
            log.warning("OPC UA: login refused for user %r", username)
            return None
        text = password.decode("utf-8", "replace") if isinstance(password, bytes) else password
        key = (username, hashlib.sha256(text.encode("utf-8")).digest())
        if key not in self._verified:
            if not check_password(text, self.users[username]):
                log.warning("OPC UA: login refused for user %r (wrong password)", username)
                return None
            self._verified.add(key)
        return User(role=UserRole.User, name=username)


class _Permissions(PermissionRuleset):
    """Anonymous: everything a user may do except calling methods; nobody writes."""

    def __init__(self):
        everything = {ua.NodeId(t) for t in USER_TYPES}
        write = ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary)
        call = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
        self._allowed = {UserRole.Anonymous: everything - {write, call},
                         UserRole.User: everything - {write},
                         UserRole.Admin: everything - {write}}

    def check_validity(self, user, action_type_id, body):
        return action_type_id in self._allowed.get(user.role, set())


def _free_port(host: str) -> int:
    """A port to announce in the endpoint URL when port 0 (any free port) was asked for."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _argument(name: str, type_id: int, description: str) -> ua.Argument:
    arg = ua.Argument()
    arg.Name = name
    arg.DataType = ua.NodeId(type_id)
    arg.ValueRank = -1
    arg.Description = ua.LocalizedText(description)
    return arg


class OpcUaFace(Face):
    """The OPC UA server face (config section ``opcua:``).

    asyncua's server runs in a thread of its own with its own event loop: building its address
    space takes seconds of CPU and each request some, and neither may hold up the command
    port. Everything that touches the daemon runs on the daemon's loop (:meth:`_on_daemon`):
    the state snapshot, the store reads and the method calls.
    """

    title = "OPC UA"
    poll_s = 0.1
    start_timeout_s = 120.0

    def __init__(self, backend: FaceBackend, settings: OpcUaConfig):
        super().__init__(backend, settings)
        self.server: Server | None = None
        self._port = settings.port
        self._wobjs: list[int] = []
        self._vars: dict[str, object] = {}     # name -> asyncua Node
        self._values: dict[tuple, object] = {}  # (name, node) -> the last value written
        self._results: dict[int, dict[str, object]] = {}
        # daemon-loop state
        self._verifications: dict[int, tuple[float, float, str, _dt.datetime]] = {}
        self._was_ready = False
        self._seen_job: object = _NOTHING   # the last_job the result objects show
        self._job = None                    # the run this face started
        # threads
        self._daemon_loop: asyncio.AbstractEventLoop | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self.settings.bind, self._port

    @property
    def endpoint(self) -> str:
        host = self.settings.bind
        return f"opc.tcp://{'[' + host + ']' if ':' in host else host}:{self._port}/wocfd/"

    # lifecycle (called on the daemon's loop)
    async def start(self) -> None:
        if self._port == 0:
            self._port = _free_port(self.settings.bind)
        if not log.isEnabledFor(logging.DEBUG):  # a line per connection and session otherwise
            logging.getLogger("asyncua").setLevel(logging.WARNING)
        self._daemon_loop = asyncio.get_running_loop()
        self._wobjs = sorted(self.backend.work_object_ids())
        started: concurrent.futures.Future = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, args=(started,), name="opcua-face",
                                        daemon=True)
        self._thread.start()
        try:
            await asyncio.wait_for(asyncio.wrap_future(started), self.start_timeout_s)
        except BaseException:
            await self.close()
            raise
        log.info("OPC UA face: endpoint %s, %d user(s) may call methods", self.endpoint,
                 len(self.settings.users))

    async def close(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        await asyncio.get_running_loop().run_in_executor(None, thread.join, 10.0)
        if thread.is_alive():
            log.error("OPC UA face: the server thread did not stop within 10 s")

    # the server's thread
    def _run(self, started: concurrent.futures.Future) -> None:
        try:
            asyncio.run(self._serve(started))
        except Exception as err:  # report a start failure to the daemon's loop
            if not started.done():
                started.set_exception(err)
            else:
                log.exception("OPC UA face: the server thread failed")

    async def _serve(self, started: concurrent.futures.Future) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = Server(user_manager=_Users(self.settings.users))
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("wocfd")
        await server.set_application_uri("urn:wocfd:daemon")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity],
                                   permission_ruleset=_Permissions())
        server.set_identity_tokens([ua.AnonymousIdentityToken, ua.UserNameIdentityToken])
        idx = await server.register_namespace(NAMESPACE)
        await self._build(server, idx)
        await self._update()
        await server.start()
        self.server = server
        started.set_result(None)
        try:
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(self._stop.wait(), self.poll_s)
                except asyncio.TimeoutError:
                    pass
                try:
                    await self._update()
                except Exception:  # a bug here must not end the face silently
                    log.exception("OPC UA face: update failed")
        finally:
            self.server = None
            await server.stop()

    async def _on_daemon(self, fn, *args):
        """``fn(*args)`` run on the daemon's event loop; its result here."""
        done: concurrent.futures.Future = concurrent.futures.Future()

        def call():
            try:
                done.set_result(fn(*args))
            except Exception as err:  # noqa: BLE001 - raised again in the caller's thread
                done.set_exception(err)

        self._daemon_loop.call_soon_threadsafe(call)
        return await asyncio.wrap_future(done)

    # the address space
    async def _variable(self, parent, idx: int, name: str, value, vtype: ua.VariantType,
                        description: str = ""):
        node = await parent.add_variable(idx, name, ua.Variant(value, vtype))
        if description:
            await node.write_attribute(ua.AttributeIds.Description,
                                       ua.DataValue(ua.Variant(ua.LocalizedText(description))))
        return node

    async def _build(self, server: Server, idx: int) -> None:
        objects = server.nodes.objects
        system = await objects.add_object(idx, "VisionSystem")
        machine = await system.add_object(idx, "VisionStateMachine")
        auto = await machine.add_object(idx, "AutomaticModeStateMachine")
        v = self._vars
        for prefix, parent in (("", machine), ("auto_", auto)):
            current = await parent.add_variable(
                idx, "CurrentState", ua.Variant(ua.LocalizedText(""), ua.VariantType.LocalizedText))
            v[prefix + "state"] = current
            v[prefix + "number"] = await current.add_property(
                idx, "Number", ua.Variant(0, ua.VariantType.UInt32))
        u16, boolean, string = ua.ObjectIds.UInt16, ua.ObjectIds.Boolean, ua.ObjectIds.String
        job_id = [_argument("JobId", string, "the run id (audit record name)")]
        await auto.add_method(idx, "StartCalibration", self._start_calibration,
                              [_argument("WorkObject", u16, "work object id"),
                               _argument("Full", boolean, "redo the camera steps (CAL,n,FULL)")],
                              job_id)
        await auto.add_method(idx, "StartVerification", self._start_verification,
                              [_argument("WorkObject", u16, "work object id")], job_id)
        await auto.add_method(idx, "Abort", self._abort, [], [])
        status = await system.add_object(idx, "Status")
        for name, vtype, description in _STATUS_VARIABLES:
            v[name] = await self._variable(status, idx, name, _ZERO[vtype], vtype, description)
        management = await system.add_object(idx, "ResultManagement")
        results = await management.add_folder(idx, "Results")
        for wobj in self._wobjs:
            node = await results.add_object(idx, f"WorkObject{wobj}")
            nodes = {}
            for name, vtype, description in _RESULT_VARIABLES:
                nodes[name] = await self._variable(node, idx, name, _ZERO.get(name, _ZERO[vtype]),
                                                   vtype, description)
            nodes["WorkObject"] = await self._variable(node, idx, "WorkObject", wobj,
                                                       ua.VariantType.UInt16)
            self._results[wobj] = nodes

    # keeping the variables current
    def _snapshot(self) -> tuple[dict, dict | None]:
        """On the daemon's loop: the values of the state variables, and those of the result
        objects when a run has ended since the last snapshot (else None)."""
        backend = self.backend
        status = backend.status()
        if status.state != "NOTREADY":
            self._was_ready = True
        top, sub = vision_states(status.state, self._was_ready)
        last = backend.last_job
        shown = last if status.state != "BUSY" else None
        if status.state == "BUSY":
            mine = self._job is not None and not self._job.done.is_set()
            job_id = getattr(self._job, "run_id", "") if mine else ""
        else:
            job_id = getattr(shown, "run_id", "") if shown is not None else ""
        values = {
            "state": ua.LocalizedText(STATE_NAMES[top]), "number": top,
            "auto_state": ua.LocalizedText(STATE_NAMES[sub]), "auto_number": sub,
            "State": status.state,
            "Verb": status.verb or (shown.verb if shown else ""),
            "WorkObject": status.wobj or (shown.wobj if shown else 0),
            "Progress": max(0, min(100, int(status.percent))) if status.state == "BUSY" else
            (100 if shown is not None and shown.code is None else 0),
            "Step": status.step,
            "ErrorCode": str(shown.code or "") if shown else "",
            "NotReady": "+".join(status.missing),
            "JobId": job_id,
        }
        if last is self._seen_job:
            return values, None
        self._seen_job = last
        if last is not None and last.verb == "VERIFY" and last.code is None:
            self._verifications[last.wobj] = (last.drift_mm, last.drift_deg,
                                              "PASS" if last.passed else "FAIL",
                                              _dt.datetime.now(_dt.timezone.utc))
        return values, {wobj: self._result_values(wobj) for wobj in self._wobjs}

    def _result_values(self, wobj: int) -> dict:
        try:
            stored = self.backend.current_result(wobj)
        except StoreError as err:
            log.error("OPC UA result of work object %d: %s", wobj, err)
            stored, state = None, "unreadable"
        else:
            state = "OK" if stored is not None else "no result"
        values: dict = {"ResultState": state}
        if stored is not None:
            xyz, rpy = geometry.pose_to_xyz_rpy_deg(stored.base_T_wobj)
            details = stored.details or {}
            frame = [float(v) for v in (*xyz, *rpy)]
            values.update(zip(("X", "Y", "Z", "Roll", "Pitch", "Yaw"), frame))
            values["Frame"] = frame
            values["BaseTWobj"] = [float(v) for v in stored.base_T_wobj.ravel()]
            for name, key in (("Uncertainty", "uncertainty_mm"),
                              ("UncertaintyAngle", "uncertainty_deg"),
                              ("Residual", "residual_mm")):
                values[name] = float(details.get(key, math.nan))
            values["ResultId"] = stored.run_id
            try:
                values["CreationTime"] = _dt.datetime.fromisoformat(stored.time_utc)
            except ValueError:
                pass
        verification = self._verifications.get(wobj)
        if verification is not None:
            for name, value in zip(("Drift", "DriftAngle", "Verdict", "VerificationTime"),
                                   verification):
                values[name] = value
        return values

    async def _set(self, name: str, value, vtype: ua.VariantType, node=None) -> None:
        key = (name, id(node))
        if self._values.get(key) == value:
            return
        self._values[key] = value
        await (node or self._vars[name]).write_value(ua.Variant(value, vtype))

    async def _update(self) -> None:
        values, results = await self._on_daemon(self._snapshot)
        for name, value in values.items():
            await self._set(name, value, _STATE_TYPES.get(name) or _TYPES[name])
        for wobj, result in (results or {}).items():
            nodes = self._results[wobj]
            for name, value in result.items():
                await self._set(name, value, _TYPES[name], nodes[name])

    # methods (only reached by an authenticated user: _Permissions)
    def _start_job(self, verb: str, wobj: int, full: bool):
        """On the daemon's loop: (job id, None) or (None, (code, text))."""
        try:
            if wobj not in self.backend.work_object_ids():
                raise CommandError(ErrorCode.INVALID_ARGUMENT, f"no work object {wobj}")
            job = self.backend.start_job(verb, wobj, full=full)
        except CommandError as err:
            return None, (err.code, err.text)
        except StoreError as err:
            return None, (err.code, str(err))
        self._job = job
        log.info("OPC UA: %s work object %d%s", verb, wobj, " FULL" if full else "")
        return getattr(job, "run_id", ""), None

    async def _start(self, verb: str, wobj, full: bool):
        wobj = int(wobj.Value if isinstance(wobj, ua.Variant) else wobj)
        job_id, refused = await self._on_daemon(self._start_job, verb, wobj, full)
        if refused is not None:
            code, text = refused
            log.warning("OPC UA: %s refused: %s %s", verb, code, text)
            await self._set("LastError", f"{code},{text}", ua.VariantType.String)
            return ua.StatusCode(STATUS_OF_CODE.get(code, ua.StatusCodes.BadInternalError))
        await self._set("LastError", "", ua.VariantType.String)
        await self._update()
        return [ua.Variant(job_id, ua.VariantType.String)]

    async def _start_calibration(self, parent, wobj, full):
        return await self._start("CAL", wobj, bool(full.Value if isinstance(full, ua.Variant)
                                                    else full))

    async def _start_verification(self, parent, wobj):
        return await self._start("VERIFY", wobj, False)

    async def _abort(self, parent):
        log.info("OPC UA: ABORT")
        await self._on_daemon(self.backend.abort, "OPC UA Abort")
        await self._update()
        return []


_NOTHING = object()
_NEVER = _dt.datetime(1601, 1, 1, tzinfo=_dt.timezone.utc)  # OPC UA's "no time"
_ZERO = {ua.VariantType.String: "", ua.VariantType.UInt16: 0, ua.VariantType.Byte: 0,
         ua.VariantType.Double: 0.0, ua.VariantType.DateTime: _NEVER,
         "Frame": [0.0] * 6, "BaseTWobj": [0.0] * 16}

_STATUS_VARIABLES = (
    ("State", ua.VariantType.String, "STATUS state: IDLE, BUSY, DONE, ERROR, NOTREADY"),
    ("Verb", ua.VariantType.String, "CAL or VERIFY: the running or last run"),
    ("WorkObject", ua.VariantType.UInt16, "work object of the running or last run"),
    ("Progress", ua.VariantType.Byte, "percent, 0-100"),
    ("Step", ua.VariantType.String, "the engine's state during a run"),
    ("JobId", ua.VariantType.String, "run id of the running or last run"),
    ("ErrorCode", ua.VariantType.String, "two-digit code of the last run's failure, or empty"),
    ("NotReady", ua.VariantType.String, "robot, camera, disk joined by +, or empty"),
    ("LastError", ua.VariantType.String, "the last refused method call: code,text"),
)

_RESULT_VARIABLES = (
    ("ResultState", ua.VariantType.String, "OK, no result, or unreadable (see the log)"),
    ("ResultId", ua.VariantType.String, "run id of the calibration that stored the frame"),
    ("CreationTime", ua.VariantType.DateTime, "when the frame was stored (UTC)"),
    ("X", ua.VariantType.Double, "frame origin x in the robot base frame, mm"),
    ("Y", ua.VariantType.Double, "frame origin y, mm"),
    ("Z", ua.VariantType.Double, "frame origin z, mm"),
    ("Roll", ua.VariantType.Double, "deg; R = Rz(yaw) Ry(pitch) Rx(roll)"),
    ("Pitch", ua.VariantType.Double, "deg"),
    ("Yaw", ua.VariantType.Double, "deg"),
    ("Frame", ua.VariantType.Double, "x, y, z mm, roll, pitch, yaw deg"),
    ("BaseTWobj", ua.VariantType.Double, "base_T_wobj, 4x4 row by row, mm"),
    ("Uncertainty", ua.VariantType.Double, "95 % bound of the origin's position, mm"),
    ("UncertaintyAngle", ua.VariantType.Double, "95 % bound of the orientation, deg"),
    ("Residual", ua.VariantType.Double, "RMS distance of the measured points from the fit, mm"),
    ("Drift", ua.VariantType.Double, "last VERIFY: origin moved by, mm"),
    ("DriftAngle", ua.VariantType.Double, "last VERIFY: rotated by, deg"),
    ("Verdict", ua.VariantType.String, "last VERIFY: PASS, FAIL, or empty"),
    ("VerificationTime", ua.VariantType.DateTime, "when the last VERIFY ended (UTC)"),
)

#: the OPC UA type of every variable the face writes
_TYPES = {name: vtype for name, vtype, _ in (*_STATUS_VARIABLES, *_RESULT_VARIABLES)}
_STATE_TYPES = {"state": ua.VariantType.LocalizedText, "auto_state": ua.VariantType.LocalizedText,
                "number": ua.VariantType.UInt32, "auto_number": ua.VariantType.UInt32}
