"""Loading a fleet file: tomllib, the strict decoder, the checks; problems get their lines."""

from __future__ import annotations

import os
import re
import tomllib

import msgspec

from fleetlib.errors import ConfigError

from .checks import check
from .decode import BAD, decode
from .locator import Locator
from .schema import FleetCfg, PathProblem


def loads(text: str, filename: str = "<string>") -> FleetCfg:
    """Parse, decode and check a fleet file's text; ConfigError with every problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"at line (\d+)", str(e))
        line = int(m.group(1)) if m else max(1, text.count("\n") + (0 if text.endswith("\n") else 1))
        msg = re.sub(r"\s*\(at (line \d+, column \d+|end of document)\)", "", str(e))
        raise ConfigError([(filename, line, "toml", f"TOML syntax error: {msg}")]) from None
    found: list[PathProblem] = []
    partial = decode(data, FleetCfg, "", found)
    if partial is not BAD:
        found.extend(check(partial))
    if found:
        loc = Locator(text)
        problems = [(filename, loc.line_of(p), p, m) for p, m in found]
        problems.sort(key=lambda t: t[1])
        raise ConfigError(problems)
    return msgspec.convert(data, FleetCfg)


def load(path: str | os.PathLike[str]) -> FleetCfg:
    """Read, decode and check a fleet file; ConfigError with every problem."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ConfigError([(name, 1, "file", f"cannot read the fleet file: {e.strerror or e}")]) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError([(name, 1, "file", f"not UTF-8 text: {e}")]) from None
    return loads(text, filename=name)
