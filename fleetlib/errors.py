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
