"""Schema version of the wire format.

One number covers every message kind: any change to any message's fields, their meaning or
the array encoding bumps it. A decoder refuses versions it does not list in
SUPPORTED_SCHEMA_VERSIONS instead of guessing, so a fleet with mixed builds fails loudly at
the first sample rather than silently misreading poses.
"""

from __future__ import annotations

__all__ = ["SCHEMA_VERSION", "SUPPORTED_SCHEMA_VERSIONS"]

#: The newest schema version. A message is written with the oldest version that can carry it
#: (``Message.wire_version``), so only messages using newer fields need a newer reader.
#: 2 (2026-12-15): Keyframe's compact form (int16 keypoints + keypoint_quant, uint8 scores +
#: score_quant, uint8 descriptor codes + descriptor_codec); all new fields are optional.
SCHEMA_VERSION: int = 2

#: Versions this build can decode. Add an old version here only together with code that
#: reads it. Version 1 is version 2 without the new optional fields, so the same code reads
#: both (recordings made before the change stay readable).
SUPPORTED_SCHEMA_VERSIONS: frozenset[int] = frozenset({1, SCHEMA_VERSION})
