"""The single exception type of the wire protocol."""

from __future__ import annotations

__all__ = ["ProtocolError"]


class ProtocolError(ValueError):
    """A message, array or key expression breaks the protocol.

    Raised by encoding, decoding, validation and key parsing alike, so a receiver needs
    exactly one ``except ProtocolError`` to drop a bad sample without dying. The text always
    starts with where the problem is (``"Keyframe.keypoints: ..."``). It subclasses
    ValueError because bad input is a value problem, and so callers that already catch
    ValueError keep working.
    """
