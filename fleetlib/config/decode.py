"""The strict decoder: a walk over the schema that collects every problem instead of
stopping at the first (unknown keys with a near-spelling suggestion, types field by field)."""

from __future__ import annotations

import difflib
import re
import typing
from typing import Any

import msgspec

from .schema import PathProblem

BAD = object()


def join_path(base: str, key: str) -> str:
    return f"{base}.{key}" if base else key


def _struct_of_list(tp: Any) -> type | None:
    if typing.get_origin(tp) is list:
        (arg,) = typing.get_args(tp)
        if isinstance(arg, type) and issubclass(arg, msgspec.Struct):
            return arg
    return None


def _type_name(value: Any) -> str:
    return {dict: "table", list: "array", str: "string", bool: "boolean", int: "integer",
            float: "float"}.get(type(value), type(value).__name__)


def decode(value: Any, tp: Any, path: str, problems: list[PathProblem]) -> Any:
    """Decode ``value`` into ``tp``; on problems append them and return ``BAD``."""
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        if not isinstance(value, dict):
            problems.append((path, f"expected a table, got {_type_name(value)}"))
            return BAD
        fields = {f.encode_name: f for f in msgspec.structs.fields(tp)}
        kwargs: dict[str, Any] = {}
        for key, sub in value.items():
            sub_path = join_path(path, key)
            field = fields.get(key)
            if field is None:
                near = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                allowed = ", ".join(fields)
                problems.append((sub_path, f"unknown key {key!r}{hint}; allowed keys: {allowed}"))
                continue
            decoded = decode(sub, field.type, sub_path, problems)
            if decoded is not BAD:
                kwargs[field.name] = decoded
            elif field.required:
                kwargs[field.name] = None       # the cross checks skip what they cannot read
        for key, field in fields.items():
            if field.required and key not in value:
                problems.append((path or key, f"missing required key {key!r}"))
                kwargs[field.name] = None
        return tp(**kwargs)
    elem = _struct_of_list(tp)
    if elem is not None:
        if not isinstance(value, list):
            problems.append((path, f"expected an array of tables, got {_type_name(value)}"))
            return BAD
        out = [decode(v, elem, f"{path}[{i}]", problems) for i, v in enumerate(value)]
        return [None if v is BAD else v for v in out]
    try:
        return msgspec.convert(value, tp)
    except msgspec.ValidationError as e:
        m = re.match(r"^(.*?)(?: - at `\$(.*)`)?$", str(e))
        msg, suffix = (m.group(1), m.group(2) or "") if m else (str(e), "")
        words = {"str": "string", "int": "integer", "bool": "boolean", "float": "number", "array": "array",
                 "object": "table", "null": "nothing"}
        msg = re.sub(r"`([^`]*)`", lambda g: words.get(g.group(1), g.group(1)), msg)
        msg = msg.replace("Expected", "expected", 1).replace(" | nothing", "")
        problems.append((path + suffix, msg))
        return BAD
