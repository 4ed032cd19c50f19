"""Schema version of the wire format.

One number covers every message kind: any change to any message's fields, their meaning or
the array encoding bumps it. A decoder refuses versions it does not list in
SUPPORTED_SCHEMA_VERSIONS instead of guessing, so a fleet with mixed builds fails loudly at
the first sample rather than silently misreading poses.
"""

from __future__ import annotations

__all__ = ["SCHEMA_VERSION", "SUPPORTED_SCHEMA_VERSIONS"]

#: The version written into the "v" field of every encoded message.
SCHEMA_VERSION: int = 1

#: Versions this build can decode. Add an old version here only together with code that
#: reads it.
SUPPORTED_SCHEMA_VERSIONS: frozenset[int] = frozenset({SCHEMA_VERSION})
