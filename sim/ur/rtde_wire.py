"""The RTDE wire format (protocol version 2) as a UR controller speaks it: message framing, the
controller's variable type table and value packing. Pure functions, no sockets.

A message is ``>HB`` (total size including the 3-byte header, type) followed by its payload.
Recipes name variables; the controller answers with their types, and data packages carry the
values in recipe order, big-endian. ur_rtde decodes with its own copy of the type table, so the
types here must be the controller's real ones (UR "Real-Time Data Exchange" guide).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

MESSAGE_NAMES = {REQUEST_PROTOCOL_VERSION: "V", GET_URCONTROL_VERSION: "v", TEXT_MESSAGE: "M",
                 DATA_PACKAGE: "U", SETUP_OUTPUTS: "O", SETUP_INPUTS: "I", START: "S",
                 PAUSE: "P"}

#: struct format of each RTDE type
TYPE_FORMATS = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}
#: how many values each type holds
TYPE_WIDTHS = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


def _output_types() -> dict[str, str]:
    t = {
        "timestamp": "DOUBLE",
        "actual_execution_time": "DOUBLE",
        "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32",
        "safety_status": "INT32", "runtime_state": "UINT32",
        "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
        "actual_tool_accelerometer": "VECTOR3D",
        "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
        "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
        "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
        "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
        "analog_io_types": "UINT32",
        "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
        "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
        "io_current": "DOUBLE",
        "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
        "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
        "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE",
        "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
        "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE",
        "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D",
        "script_control_line": "UINT32",
        "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    }
    for name in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment",
                 "actual_q", "actual_qd", "actual_current", "joint_control_output",
                 "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose",
                 "target_TCP_speed", "joint_temperatures", "actual_joint_voltage",
                 "ft_raw_wrench", "actual_current_window", "actual_current_as_torque"):
        t[name] = "VECTOR6D"
    for n in range(48):
        t[f"output_int_register_{n}"] = "INT32"
        t[f"output_double_register_{n}"] = "DOUBLE"
        t[f"input_int_register_{n}"] = "INT32"
        t[f"input_double_register_{n}"] = "DOUBLE"
    for n in range(64, 128):
        t[f"output_bit_register_{n}"] = "BOOL"
        t[f"input_bit_register_{n}"] = "BOOL"
    return t


def _input_types() -> dict[str, str]:
    t = {
        "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D",
    }
    for n in range(48):
        t[f"input_int_register_{n}"] = "INT32"
        t[f"input_double_register_{n}"] = "DOUBLE"
    for n in range(64, 128):
        t[f"input_bit_register_{n}"] = "BOOL"
    return t


OUTPUT_TYPES: dict[str, str] = _output_types()
INPUT_TYPES: dict[str, str] = _input_types()


class WireError(ValueError):
    """A malformed RTDE message."""


def frame(message_type: int, payload: bytes = b"") -> bytes:
    """One RTDE message: header and payload."""
    return HEADER.pack(HEADER.size + len(payload), message_type) + payload


def split_messages(buffer: bytearray) -> list[tuple[int, bytes]]:
    """Remove and return every complete ``(type, payload)`` at the front of ``buffer``."""
    out = []
    while len(buffer) >= HEADER.size:
        size, kind = HEADER.unpack_from(buffer)
        if size < HEADER.size:
            raise WireError(f"RTDE message claims {size} bytes, less than its header")
        if len(buffer) < size:
            break
        out.append((kind, bytes(buffer[HEADER.size:size])))
        del buffer[:size]
    return out


def parse_names(payload: bytes) -> list[str]:
    """The comma-separated variable names of a setup request (ur_rtde ends them with a comma)."""
    return [n for n in payload.decode("ascii", "replace").split(",") if n]


def recipe_struct(types: Sequence[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))


def pack_values(recipe_id: int, types: Sequence[str], values: Sequence[Any]) -> bytes:
    """A data-package payload: the recipe id, then the values flattened in recipe order."""
    flat: list[Any] = []
    for kind, value in zip(types, values):
        if kind in TYPE_WIDTHS:
            flat.extend(value)
        else:
            flat.append(value)
    return struct.pack(">B", recipe_id) + recipe_struct(types).pack(*flat)


def unpack_values(types: Sequence[str], data: bytes) -> list[Any]:
    """Values of a data package (without its recipe id byte), vectors as lists."""
    st = recipe_struct(types)
    if len(data) != st.size:
        raise WireError(f"data package has {len(data)} bytes, the recipe needs {st.size}")
    flat = list(st.unpack(data))
    out: list[Any] = []
    for kind in types:
        width = TYPE_WIDTHS.get(kind, 1)
        chunk = flat[:width]
        del flat[:width]
        out.append(list(chunk) if kind in TYPE_WIDTHS else chunk[0])
    return out


def zero_value(kind: str) -> Any:
    if kind in TYPE_WIDTHS:
        return [0.0 if "D" in kind[-1] else 0] * TYPE_WIDTHS[kind]
    if kind == "DOUBLE":
        return 0.0
    if kind == "BOOL":
        return False
    return 0
