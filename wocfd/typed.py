"""Typed options: YAML values checked against Python annotations.

The signature is the schema: a plugin's constructor or a settings dataclass declares its options
with type hints and defaults, and a YAML mapping is checked against them. PyYAML reads ``no`` as
``False`` and ``1e3`` as a string, so nothing is taken on trust. Errors name file, key and reason.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import types
import typing
from collections.abc import Mapping
from typing import Any

from .errors import ConfigError


def require_positive(**values: float) -> None:
    """Check that every value is a positive number (NaN is not).

    :raises ValueError: naming the first that is not
    """
    for name, value in values.items():
        if not value > 0.0:
            raise ValueError(f"{name} must be positive, got {value!r}")


def typed_arguments(cls: type, options: Mapping[str, Any], *, file: str, key: str,
                    reserved: frozenset[str] = frozenset()) -> dict[str, Any]:
    """Check ``options`` against the keyword parameters of ``cls.__init__``; return them with
    ints widened to floats where a float is expected and lists turned into tuples where a tuple
    is expected.

    :raises ConfigError: the first problem :func:`argument_errors` finds
    """
    arguments, errors = argument_errors(cls, options, file=file, key=key, reserved=reserved)
    if errors:
        raise errors[0]
    return arguments


def argument_errors(cls: type, options: Mapping[str, Any], *, file: str, key: str,
                    reserved: frozenset[str] = frozenset(),
                    owner: str = "") -> tuple[dict[str, Any], list[ConfigError]]:
    """The options that fit the keyword parameters of ``cls.__init__`` (converted as by
    :func:`typed_arguments`) and every problem with the others: unknown, mistyped, missing.
    ``owner`` (a plugin name) goes into the messages."""
    params = {n: p for n, p in inspect.signature(cls.__init__).parameters.items()
              if n != "self" and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
              and n not in reserved}
    try:
        hints = typing.get_type_hints(cls.__init__)
    except Exception:  # noqa: BLE001 (unresolvable annotations in third-party code: names only)
        hints = {}
    of = f" of {owner!r}" if owner else ""
    arguments: dict[str, Any] = {}
    errors: list[ConfigError] = []
    for name, value in options.items():
        if name not in params:
            accepted = ", ".join(sorted(params)) or "none"
            errors.append(ConfigError(file, f"{key}.{name}",
                                      f"unknown option{of} (accepted: {accepted})"))
            continue
        try:
            arguments[name] = coerce(value, hints.get(name, Any), file=file, key=f"{key}.{name}")
        except ConfigError as err:
            errors.append(err)
    errors.extend(ConfigError(file, f"{key}.{name}", f"required option{of} is missing")
                  for name, p in params.items()
                  if p.default is inspect.Parameter.empty and name not in options)
    return arguments, errors


def coerce(value: Any, hint: Any, *, file: str, key: str) -> Any:
    """``value`` checked against the type ``hint`` (bool, int, float, str, list/tuple of those,
    Optional, Literal); raises ConfigError naming ``key``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in args:
            if option is type(None):
                continue
            try:
                return coerce(value, option, file=file, key=key)
            except ConfigError as err:
                errors.append(err.reason)
        raise ConfigError(file, key, " or ".join(errors))
    if origin is typing.Literal:
        if value in args:
            return value
        raise ConfigError(file, key, f"must be one of {', '.join(map(repr, args))}, got {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(file, key, f"must be a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(file, key, f"must have {len(args)} entries, got {len(value)}")
            items = [coerce(v, a, file=file, key=f"{key}[{i}]")
                     for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_hint = args[0] if args else Any
            items = [coerce(v, item_hint, file=file, key=f"{key}[{i}]")
                     for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"must be a mapping, got {value!r}")
        return dict(value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(file, key, f"must be true or false, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(file, key, f"must be a whole number, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ConfigError(file, key, f"must be a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(file, key, f"must be a string, got {value!r}")
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        return dataclass_from_mapping(hint, value, file=file, key=key)    # a nested block
    if isinstance(hint, type) and isinstance(value, hint):
        return value
    raise ConfigError(file, key, f"must be {getattr(hint, '__name__', hint)}, got {value!r}")


def file_key(field_name: str) -> str:
    """The key a field is written as in a file: angles are degrees there, radians inside
    (``max_step_rad`` is written ``max_step_deg``, ``max_speed_rad_s`` ``max_speed_deg_s``)."""
    for inner, outer in (("_rad_s", "_deg_s"), ("_rad", "_deg")):
        if field_name.endswith(inner):
            return field_name[: -len(inner)] + outer
    return field_name


def _to_radians(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return type(value)(_to_radians(v) for v in value)
    return None if value is None else math.radians(value)


def dataclass_from_mapping(cls: type, mapping: Any, *, file: str, key: str):
    """Build the dataclass ``cls`` from a YAML mapping, checking every key against the field
    annotations; ``*_deg`` keys fill ``*_rad`` fields (see :func:`file_key`)."""
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise ConfigError(file, key, f"must be a mapping, got {mapping!r}")
    hints = typing.get_type_hints(cls)
    fields = {file_key(f.name): f for f in dataclasses.fields(cls) if f.init}
    out: dict[str, Any] = {}
    for name, value in mapping.items():
        field = fields.get(name)
        if field is None:
            raise ConfigError(file, f"{key}.{name}",
                              f"unknown key (accepted: {', '.join(sorted(fields))})")
        checked = coerce(value, hints[field.name], file=file, key=f"{key}.{name}")
        out[field.name] = _to_radians(checked) if name != field.name else checked
    missing = [k for k, f in fields.items() if f.name not in out and
               f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(file, f"{key}.{missing[0]}", "required key is missing")
    try:
        return cls(**out)
    except (TypeError, ValueError) as err:
        raise ConfigError(file, key, str(err)) from err


def dataclass_to_mapping(obj: Any) -> dict[str, Any]:
    """The inverse of :func:`dataclass_from_mapping`: file keys, degrees for ``*_rad`` fields."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = dataclass_to_mapping(value)
            continue
        if file_key(f.name) != f.name:
            value = (type(value)(math.degrees(v) for v in value)
                     if isinstance(value, (list, tuple)) else
                     None if value is None else math.degrees(value))
        out[file_key(f.name)] = list(value) if isinstance(value, tuple) else value
    return out
