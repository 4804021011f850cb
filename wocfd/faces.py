"""Faces of the daemon beside the command port: a Modbus/TCP server for PLCs, an OPC UA server
for MES and SCADA, ... (``docs/plc.md``, ``docs/opcua.md``).

A face is a plugin like a robot or a camera driver (entry-point group ``wocfd.faces``; the
vendor library stays in ``wocfd.drivers``). It runs on the daemon's event loop and reaches the
daemon only through :class:`FaceBackend`, the command port's :class:`~wocfd.server.Backend`
plus the last finished job: it starts runs with ``start_job`` and ``abort``, so the command
port's rules (one run at a time, the same error codes, nothing moves without a request) hold
for every face without being written twice. A face never talks to the robot or the camera.

Each face has a config section of its own (``plc:``, ``opcua:``); a missing section is a face
that is off.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import secrets
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Protocol

from .errors import ConfigError, DriverNotFoundError, DriverUnavailableError
from .plugins import missing_module_hint
from .server import Backend, JobView

log = logging.getLogger(__name__)

FACE_GROUP = "wocfd.faces"


def _check_bind(bind: str, port: int) -> None:
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be 0..65535, got {port}")
    try:
        ipaddress.ip_address(bind)
    except ValueError:
        raise ValueError(f"bind must be an IP address, got {bind!r}") from None


@dataclass(frozen=True)
class PlcConfig:
    """The Modbus/TCP server face (section ``plc:``; ``docs/plc.md``). ``unit`` is the unit id
    it answers (1-247), besides 255, the Modbus/TCP "this server" id."""

    bind: str = "127.0.0.1"
    port: int = 502
    unit: int = 1

    def __post_init__(self):
        _check_bind(self.bind, self.port)
        if not 1 <= self.unit <= 247:
            raise ValueError(f"unit must be 1..247, got {self.unit}")


@dataclass(frozen=True)
class OpcUaConfig:
    """The OPC UA server face (section ``opcua:``; ``docs/opcua.md``). ``users`` maps a user
    name to a password hash (``python -m wocfd.faces --hash-password``); only
    those users may call methods, anonymous clients only read."""

    bind: str = "127.0.0.1"
    port: int = 4840
    users: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        _check_bind(self.bind, self.port)
        for name, digest in self.users.items():
            if not isinstance(digest, str) or not digest.startswith("pbkdf2_sha256$"):
                raise ValueError(f"users: {name!r}: not a password hash (make one with "
                                 "python -m wocfd.faces --hash-password)")


def hash_password(password: str, *, salt: bytes | None = None,
                  iterations: int = 200_000) -> str:
    """``pbkdf2_sha256$<iterations>$<salt hex>$<hash hex>``: what ``opcua.users`` holds."""
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha256", password.encode("utf-8"), salt, iterations)
    return f"pbkdf2_sha256${iterations}${salt.hex()}${digest.hex()}"


def check_password(password: str, stored: str) -> bool:
    """Whether ``password`` matches a :func:`hash_password` string (constant time)."""
    try:
        scheme, iterations, salt, digest = stored.split("$")
        ours = hashlib.pbkdf2_hmac("sha256", password.encode("utf-8"), bytes.fromhex(salt),
                                   int(iterations))
    except (ValueError, TypeError):
        return False
    return scheme == "pbkdf2_sha256" and hmac.compare_digest(ours.hex(), digest)


#: ``wocfd serve --sim --opcua-port N``: the simulator's one user, ``sim`` with password ``sim``
SIM_OPCUA_USERS = {"sim": "pbkdf2_sha256$100000$77f0c1d1e2a3b4c5d6e7f8091a2b3c4d$"
                          "e305ac755c510c1d277aad9a1ec2ca5f7ee709ca475914555a6ef36cccb7a2c9"}

#: config section -> (entry-point name in ``wocfd.faces``, settings class)
SECTIONS: dict[str, tuple[str, type]] = {"plc": ("modbus", PlcConfig),
                                         "opcua": ("opcua", OpcUaConfig)}


class FaceBackend(Backend, Protocol):
    """What a face may use of the daemon."""

    #: the running configuration (``config.server.networks`` is the client allowlist)
    config: Any

    @property
    def last_job(self) -> JobView | None:
        """The last finished run (its ``code``, VERIFY's drift and verdict), or None."""


class Face(ABC):
    """A protocol face on the daemon's event loop.

    :param backend: the daemon
    :param settings: the face's config section (a :data:`SECTIONS` settings object)
    """

    #: for log lines: "Modbus/TCP", "OPC UA"
    title = "face"

    def __init__(self, backend: FaceBackend, settings: Any):
        self.backend = backend
        self.settings = settings

    @abstractmethod
    async def start(self) -> None:
        """Start serving. :raises OSError: the port cannot be bound"""

    @abstractmethod
    async def close(self) -> None:
        """Stop serving and drop every client; idempotent."""

    @property
    @abstractmethod
    def address(self) -> tuple[str, int]:
        """The bound (address, port); the real port when 0 was asked for."""


def load_face(section: str) -> type[Face]:
    """The face class serving config section ``section``.

    :raises DriverNotFoundError: no face registered under that name
    :raises DriverUnavailableError: it failed to import (e.g. its extra is not installed)
    """
    name = SECTIONS[section][0]
    matches = [ep for ep in metadata.entry_points(group=FACE_GROUP) if ep.name == name]
    if not matches:
        raise DriverNotFoundError(f"no face named {name!r} is installed")
    try:
        cls = matches[0].load()
    except ModuleNotFoundError as err:  # an extra that is not installed
        raise DriverUnavailableError(f"face {name!r} ({matches[0].value}) needs "
                                     f"{missing_module_hint(err)}") from err
    except Exception as err:  # a broken plugin
        raise DriverUnavailableError(f"face {name!r} ({matches[0].value}) failed to import: "
                                     f"{type(err).__name__}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, Face)):
        raise DriverUnavailableError(f"face {name!r} ({matches[0].value}) is not a Face")
    return cls


async def start_faces(backend: FaceBackend) -> list[Face]:
    """Start every face whose section is in the config. A face whose port cannot be bound is
    logged and left out: the cell runs on with the command port (as it does without its web
    page), and the PLC sees its connection refused.

    :raises ConfigError: a configured face is not installed or cannot be imported (the ones
        already started are closed again)
    """
    config = backend.config
    started: list[Face] = []
    try:
        for section in SECTIONS:
            settings = getattr(config, section, None)
            if settings is None:
                continue
            try:
                cls = load_face(section)
            except (DriverNotFoundError, DriverUnavailableError) as err:
                raise ConfigError(config.source, section, f"{err} (is its extra installed? "
                                  f"pip install 'wocfd[{SECTIONS[section][0]}]')") from err
            face = cls(backend, settings)
            try:
                await face.start()
            except OSError as err:
                log.error("%s face not started on %s:%d: %s; the command port runs on",
                          face.title, settings.bind, settings.port, err)
                await face.close()
                continue
            started.append(face)
            host, port = face.address
            log.info("%s face on %s:%d", face.title, host, port)
    except BaseException:
        await stop_faces(started)
        raise
    return started


async def stop_faces(faces: list[Face]) -> None:
    for face in reversed(faces):
        try:
            await face.close()
        except Exception:  # one face must not keep the others (or the daemon) from stopping
            log.exception("closing the %s face", face.title)


def main(argv: list[str] | None = None) -> int:
    """``python -m wocfd.faces --hash-password``: a hash for ``opcua.users`` from a password
    read from stdin (one line) or asked for at the terminal."""
    argv = sys.argv[1:] if argv is None else argv
    if argv != ["--hash-password"]:
        print("usage: python -m wocfd.faces --hash-password  (password on stdin)",
              file=sys.stderr)
        return 2
    if sys.stdin.isatty():
        import getpass
        password = getpass.getpass("password: ")
    else:
        password = sys.stdin.readline().rstrip("\r\n")
    if not password:
        print("empty password refused", file=sys.stderr)
        return 1
    print(hash_password(password))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
