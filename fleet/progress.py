"""The live progress view of `fleet up` and `fleet replay`: a rich table on a terminal, plain
lines every few seconds otherwise."""

from __future__ import annotations

import sys
import time

from .supervisor import Supervisor


def fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return str(n)


class Progress:
    """A rich live table on a terminal; plain lines every ``period_s`` otherwise."""

    def __init__(self, robots: list[str], duration_s: float, *, enabled: bool = True, period_s: float = 5.0,
                 stream=None) -> None:
        self.robots = robots
        self.duration_s = duration_s
        self.stream = stream or sys.stdout
        self.enabled = enabled
        self.tty = enabled and self.stream.isatty()
        self.period_s = period_s
        self._next = 0.0
        self._live = None

    def _table(self, snap: dict, sup: Supervisor):
        from rich.table import Table

        dur = f" / {self.duration_s:.0f} s" if self.duration_s else ""
        t = Table(title=f"sim time {snap['stamp']:.1f} s{dur}   real-time factor {snap['rtf']:.2f}   "
                        f"recorded {snap['messages']} msgs, {fmt_bytes(snap['bytes'])}")
        for col in ("robot", "agent", "landmarks", "merges", "bytes exchanged", "restarts"):
            t.add_column(col, justify="left" if col in ("robot", "agent") else "right")
        for n in self.robots:
            st = snap["stats"].get(n, {})
            c = sup.children.get(f"agent-{n}")
            state = "alive" if n in snap["alive"] else ("starting" if c is not None and c.running else "down")
            t.add_row(n, state, str(st.get("landmarks", "-")), str(st.get("merges", "-")),
                      fmt_bytes(st.get("bytes_exchanged", 0)), str(c.restarts if c else 0))
        return t

    def line(self, snap: dict, sup: Supervisor) -> str:
        parts = [f"t={snap['stamp']:.1f}s rtf={snap['rtf']:.2f}"]
        for n in self.robots:
            st = snap["stats"].get(n, {})
            c = sup.children.get(f"agent-{n}")
            parts.append(f"{n}: lm={st.get('landmarks', '-')} merges={st.get('merges', '-')} "
                         f"bytes={st.get('bytes_exchanged', 0)} restarts={c.restarts if c else 0}")
        return " | ".join(parts)

    def update(self, snap: dict, sup: Supervisor) -> None:
        if not self.enabled:
            return
        if self.tty:
            from rich.console import Console
            from rich.live import Live

            if self._live is None:
                self._live = Live(self._table(snap, sup), console=Console(file=self.stream), refresh_per_second=4,
                                  transient=False)
                self._live.start()
            else:
                self._live.update(self._table(snap, sup))
            return
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.period_s
            print(self.line(snap, sup), file=self.stream, flush=True)

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None
