"""The one exception type (and one warning) that the dataset readers raise."""

from __future__ import annotations

from os import PathLike


class DatasetError(ValueError):
    """A sequence or scan on disk is missing, malformed or inconsistent.

    Subclasses ValueError so that callers who only care about "bad input" can catch that.
    The message always starts with the offending file or folder, so a user can find it.
    """

    def __init__(self, problem: str, path: str | PathLike[str] | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else str(path)
        super().__init__(problem if path is None else f"{path}: {problem}")


class NonFinitePointsWarning(UserWarning):
    """Points with NaN/inf values were dropped while reading a scan (organised clouds mark
    missing returns that way). A separate category so callers can filter or escalate it."""
