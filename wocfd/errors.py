"""The one error tree of wocfd.

::

    WocfdError
     +-- ConfigError (ValueError)            a bad config or scene file: names file, key, reason
     +-- DriverNotFoundError (LookupError)   no plugin of that name is installed
     +-- DriverUnavailableError              the plugin exists but failed to import
     +-- DriverInitializationError           the plugin refused its options
     +-- DriverOperationError                a device operation failed
     |    +-- DriverTimeoutError (TimeoutError)
     |    +-- ConnectionLostError (ConnectionError)
     |    +-- RobotFaultError                protective stop, e-stop, program stopped
     |    +-- StaleStateError                refusing to move on old robot state
     |    +-- UnreachableError               the target is outside reach or joint limits
     |    +-- ProtocolError                  the controller refused a request or replied unparseably
     |    +-- CameraError
     |         +-- CameraTimeoutError (TimeoutError)   no fresh frame within the deadline
     +-- LimitViolation                      the safety gate refused a motion
     +-- VisionError                         no usable feature in the image
     +-- CalibrationError                    a calibration step failed (names step and reason)
     |    +-- CalibrationAborted
     +-- TransitionNotAllowed                the state machine was asked for a transition it lacks
     +-- StoreError                          an unreadable or foreign file in the state directory
     +-- CommandError                        a command-port request refused (carries its code)

Every error carries ``code``: the :class:`ErrorCode` the command port puts in an ``ER`` reply.
"""

from __future__ import annotations

import enum


class ErrorCode(str, enum.Enum):
    """The command port's error codes (docs/protocol.md), each with its text. A member is the
    two-digit string itself (``ErrorCode.BUSY == "04"``, ``str()`` and ``format()`` give "04"),
    so it goes onto the wire, into JSON and through the worker pipe unchanged."""

    UNKNOWN_COMMAND = "01", "unknown command"
    WRONG_ARGUMENT_COUNT = "02", "wrong argument count"
    INVALID_ARGUMENT = "03", "invalid argument"
    BUSY = "04", "busy"
    NOT_READY = "05", "not ready"
    NO_RESULT = "06", "no result"
    CALIBRATION_FAILED = "07", "calibration failed"
    CAMERA_ERROR = "08", "camera error"
    ROBOT_ERROR = "09", "robot error"
    TIMEOUT = "10", "timeout"
    BAD_LINE = "11", "line too long or not ASCII"
    ABORTED = "12", "aborted"
    STORE_UNREADABLE = "13", "stored data unreadable"
    INTERNAL = "99", "internal error"

    def __new__(cls, code: str, text: str):
        member = str.__new__(cls, code)
        member._value_ = code
        member.text = text
        return member

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


class WocfdError(Exception):
    """Base of every error wocfd raises on purpose."""

    code: ErrorCode = ErrorCode.INTERNAL


class ConfigError(WocfdError, ValueError):
    """A configuration or scene file is invalid.

    The message always names the file, the key (dotted path) and the reason.
    """

    code = ErrorCode.INVALID_ARGUMENT

    def __init__(self, file: str, key: str, reason: str):
        self.file = file
        self.key = key
        self.reason = reason
        super().__init__(f"{file}: {key}: {reason}")


class DriverNotFoundError(WocfdError, LookupError):
    code = ErrorCode.NOT_READY


class DriverUnavailableError(WocfdError):
    code = ErrorCode.NOT_READY


class DriverInitializationError(WocfdError):
    code = ErrorCode.NOT_READY


class DriverOperationError(WocfdError):
    code = ErrorCode.ROBOT_ERROR


class DriverTimeoutError(DriverOperationError, TimeoutError):
    code = ErrorCode.TIMEOUT


class ConnectionLostError(DriverOperationError, ConnectionError):
    code = ErrorCode.ROBOT_ERROR


class RobotFaultError(DriverOperationError):
    code = ErrorCode.ROBOT_ERROR


class StaleStateError(DriverOperationError):
    code = ErrorCode.ROBOT_ERROR


class UnreachableError(DriverOperationError):
    code = ErrorCode.ROBOT_ERROR


class ProtocolError(DriverOperationError):
    """The controller answered with an error (a Modbus exception, an error token) or with a reply
    the driver cannot parse; usually a register map or command table that does not match."""

    code = ErrorCode.ROBOT_ERROR


class CameraError(DriverOperationError):
    code = ErrorCode.CAMERA_ERROR


class CameraTimeoutError(CameraError, TimeoutError):
    """No frame exposed after the asked time arrived before the deadline."""

    code = ErrorCode.TIMEOUT


class LimitViolation(WocfdError):
    """The safety gate refused a motion before anything reached the driver."""

    code = ErrorCode.ROBOT_ERROR


class VisionError(WocfdError):
    code = ErrorCode.CAMERA_ERROR


class CalibrationError(WocfdError):
    """A calibration step failed; ``step`` names it."""

    code = ErrorCode.CALIBRATION_FAILED

    def __init__(self, step: str, reason: str):
        self.step = step
        self.reason = reason
        super().__init__(f"{step}: {reason}")


class CalibrationAborted(CalibrationError):
    code = ErrorCode.ABORTED


class TransitionNotAllowed(WocfdError):
    code = ErrorCode.INTERNAL


class StoreError(WocfdError):
    code = ErrorCode.STORE_UNREADABLE


class CommandError(WocfdError):
    """A command-port request that cannot be carried out; ``code`` goes into the ER reply.

    :raises ValueError: ``code`` is not one of :class:`ErrorCode`
    """

    def __init__(self, code: ErrorCode | str, text: str):
        self.code = ErrorCode(code)
        self.text = text
        super().__init__(f"{self.code}: {text}")
