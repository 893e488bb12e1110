"""The one error a scenario can raise, naming the file and the YAML path."""

from __future__ import annotations


class ScenarioError(ValueError):
    """A scenario that cannot be used, with the place it comes from."""

    def __init__(self, source: str, path: str, message: str):
        self.source, self.path, self.message = source, path, message
        where = f"{source}: {path}: " if path else f"{source}: "
        super().__init__(where + message)


def brief(value: object, limit: int = 60) -> str:
    """A short excerpt of ``repr(value)`` for an error message (never the whole of a huge value)."""
    return clip(repr(value), limit)


def clip(text: str, limit: int = 300) -> str:
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"
