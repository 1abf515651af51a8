"""One root exception for the project, one subclass per package (evo's style)."""

from __future__ import annotations


class MrslamError(Exception):
    """Root of every error this project raises on purpose."""


class ConfigError(MrslamError):
    """A fleet file or command line is invalid. Carries every problem found.

    ``problems`` is a list of ``(file, line, path, message)``; ``str()`` renders
    them one per line as ``FILE:LINE: path.to.field: message``.
    """

    def __init__(self, problems: list[tuple[str, int, str, str]]):
        self.problems = list(problems)
        super().__init__("\n".join(f"{f}:{ln}: {p}: {m}" for f, ln, p, m in self.problems))


class MessageError(MrslamError, ValueError):
    """A bus message failed to decode or validate (counted and dropped by receivers)."""


class GeometryError(MrslamError, ValueError):
    """Degenerate geometry, e.g. coincident landmarks when aligning frames."""


class SimError(MrslamError):
    """The simulator could not build or run the world."""


class AgentError(MrslamError):
    """A robot agent failed."""


class MergeError(MrslamError, ValueError):
    """A peer posterior or transform was rejected by the merger."""


class BridgeError(MrslamError, ValueError):
    """A ROS 2 sample or name the bridge cannot translate (counted and dropped by the bridge)."""


class BusError(MrslamError):
    """A Zenoh session could not be opened (a port taken, unusable TLS files, a bad endpoint)."""


class NotAnswering(BusError):
    """Nothing answered at the endpoints a session connects to within the wait.

    ``endpoints``: those endpoints; ``accepting``: those of them where something accepted a
    TCP connection all the same (a Zenoh session could not be set up with it: another
    protocol, TLS refused); ``waited_s``: how long it waited.
    """

    def __init__(self, endpoints, waited_s: float, accepting=()):
        self.endpoints = list(endpoints)
        self.accepting = list(accepting)
        self.waited_s = float(waited_s)
        silent = [e for e in self.endpoints if e not in self.accepting]
        parts = []
        if silent:
            parts.append(f"nothing is answering at {', '.join(silent)}")
        if self.accepting:
            parts.append(f"{', '.join(self.accepting)} accepts connections, but no Zenoh session could be set up "
                         "with it (not a Zenoh endpoint, or TLS/certificates refused)")
        super().__init__("; ".join(parts) or "no endpoint to connect to")
