"""Config coercion: a backend's (or wrapper's) ``Config`` dataclass from JSON-like values, with
every unknown key and wrongly typed value refused by name."""

from __future__ import annotations

import dataclasses
from typing import Any

from topocli.core.errors import BackendError


def _coerce(value: Any, tp: Any) -> tuple[bool, Any]:
    """(ok, value converted) for a config value against a field type: int (not bool), float
    (ints accepted), bool, str, tuples (from JSON lists, elements checked), unions, None."""
    import types
    import typing

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            ok, v = _coerce(value, arg)
            if ok:
                return True, v
        return False, value
    if tp is type(None):
        return value is None, value
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return ok, float(value) if ok else value
    if tp is str:
        return isinstance(value, str), value
    if origin is tuple or tp is tuple:
        if not isinstance(value, list | tuple):
            return False, value
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        if not args:
            return True, tuple(value)
        out = []
        for v in value:
            ok, c = _coerce(v, args[0])
            if not ok:
                return False, value
            out.append(c)
        return True, tuple(out)
    return True, value  # a type we do not check


def config_from_dict(config_cls: type, values: dict[str, Any], where: str):
    """Build a Config dataclass, refusing unknown keys and values of the wrong type with a
    message naming ``where`` and the field."""
    import typing

    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise BackendError(f"{where}: unknown config field(s) {unknown} (known: {sorted(names)})")
    try:
        hints = typing.get_type_hints(config_cls)
    except Exception:  # noqa: BLE001 - an annotation we cannot resolve: no type check then
        hints = {}
    values = dict(values)
    for key, value in values.items():
        if key in hints:
            ok, converted = _coerce(value, hints[key])
            if not ok:
                raise BackendError(
                    f"{where}: {key}: expected {_type_name(hints[key])}, got {value!r}"
                )
            values[key] = converted
    try:
        return config_cls(**values)
    except (TypeError, ValueError) as exc:
        raise BackendError(f"{where}: invalid config ({exc})") from None


def _type_name(tp: Any) -> str:
    import typing

    if typing.get_args(tp):  # tuple[int, ...], int | None
        return str(tp).replace("typing.", "")
    return getattr(tp, "__name__", str(tp))
