"""TOML line locator: a path of the fleet file (0-based indices, ``robots[1].name``) -> its line.

The text has already been parsed by tomllib when this runs; the locator only has to find
where each table, array element and key starts, so that every problem of ``fleet check``
carries a line number.
"""

from __future__ import annotations

import re

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


class Locator:
    """Maps every table header, key and array element of a TOML text to its line.

    The text has already been parsed by tomllib, so this scanner can be lenient: it only
    needs to know where keys, headers and array elements start.
    """

    def __init__(self, text: str):
        self.text = text
        self.pos = 0
        self.line = 1
        self.lines: dict[str, int] = {}
        self._aot_last: dict[str, int] = {}   # array-of-tables path -> index of its last table
        try:
            self._document()
        except (IndexError, ValueError):  # pragma: no cover - the text was valid TOML
            pass

    # -- lookup ---------------------------------------------------------------
    def line_of(self, path: str) -> int:
        """The line of ``path``, else of its nearest enclosing key or table, else 1."""
        while path:
            if path in self.lines:
                return self.lines[path]
            stripped = re.sub(r"(\.[^.\[\]]+|\[\d+\])$", "", path)
            if stripped == path:
                break
            path = stripped
        return 1

    # -- scanning -------------------------------------------------------------
    def _peek(self, n: int = 1) -> str:
        return self.text[self.pos:self.pos + n]

    def _advance(self, n: int = 1) -> None:
        chunk = self.text[self.pos:self.pos + n]
        self.line += chunk.count("\n")
        self.pos += n

    def _record(self, path: str) -> None:
        self.lines.setdefault(path, self.line)

    def _skip(self, newlines: bool) -> None:
        while self.pos < len(self.text):
            c = self.text[self.pos]
            if c in " \t\r" or (newlines and c == "\n"):
                self._advance()
            elif c == "#":
                end = self.text.find("\n", self.pos)
                self._advance((len(self.text) if end < 0 else end) - self.pos)
            else:
                return

    def _string(self) -> str:
        q = self._peek()
        if self._peek(3) == q * 3:
            end = self.text.find(q * 3, self.pos + 3)
            while end >= 0 and self.text[end + 3:end + 4] == q:   # """a"""" style endings
                end += 1
            body = self.text[self.pos + 3:end]
            self._advance(end + 3 - self.pos)
            return body
        i = self.pos + 1
        while self.text[i] != q:
            i += 2 if (q == '"' and self.text[i] == "\\") else 1
        body = self.text[self.pos + 1:i]
        self._advance(i + 1 - self.pos)
        return body

    def _key(self) -> list[str]:
        parts = []
        while True:
            self._skip(False)
            if self._peek() in ("'", '"'):
                parts.append(self._string())
            else:
                m = _BARE_KEY.match(self.text, self.pos)
                if not m:
                    raise ValueError("bad key")
                parts.append(m.group(0))
                self._advance(m.end() - self.pos)
            self._skip(False)
            if self._peek() != ".":
                return parts
            self._advance()

    def _resolve(self, base: str, parts: list[str]) -> str:
        path = base
        for part in parts:
            path = f"{path}.{part}" if path else part
            self._record(path)
            if path in self._aot_last:
                path = f"{path}[{self._aot_last[path]}]"
        return path

    def _document(self) -> None:
        table = ""
        while True:
            self._skip(True)
            if self.pos >= len(self.text):
                return
            if self._peek(2) == "[[":
                self._advance(2)
                parts = self._key()
                parent = self._resolve("", parts[:-1])
                full = f"{parent}.{parts[-1]}" if parent else parts[-1]
                self._record(full)
                idx = self._aot_last.get(full, -1) + 1
                self._aot_last[full] = idx
                table = f"{full}[{idx}]"
                self._record(table)
                self._advance(2)
            elif self._peek() == "[":
                self._advance()
                table = self._resolve("", self._key())
                self._record(table)
                self._advance()
            else:
                path = self._resolve(table, self._key())
                self._skip(False)
                self._advance()  # '='
                self._value(path)

    def _value(self, path: str) -> None:
        self._skip(False)
        c = self._peek()
        if c == "[":
            self._advance()
            i = 0
            while True:
                self._skip(True)
                if self._peek() == "]":
                    self._advance()
                    return
                self._record(f"{path}[{i}]")
                self._value(f"{path}[{i}]")
                self._skip(True)
                if self._peek() == ",":
                    self._advance()
                    i += 1
        elif c == "{":
            self._advance()
            while True:
                self._skip(False)
                if self._peek() == "}":
                    self._advance()
                    return
                sub = self._resolve(path, self._key())
                self._skip(False)
                self._advance()  # '='
                self._value(sub)
                self._skip(False)
                if self._peek() == ",":
                    self._advance()
        elif c in ("'", '"'):
            self._string()
        else:
            m = re.compile(r"[^,\]\}#\n]*").match(self.text, self.pos)
            self._advance(m.end() - self.pos)


def locate_lines(text: str) -> dict[str, int]:
    """Every TOML path of ``text`` (``robots[1].pose``, ``world.landmarks[2]``) -> its line."""
    return dict(Locator(text).lines)
