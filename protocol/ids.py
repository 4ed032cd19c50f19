"""Robot and fleet ids: the only user text that ends up inside key expressions.

The charset [A-Za-z0-9_-] excludes everything Zenoh gives meaning to (``/`` separates
chunks, ``*`` and ``**`` are wildcards, ``$*`` is a sub-chunk wildcard, ``?`` starts query
parameters, ``#`` is reserved), so an id is always exactly one literal chunk. It is also a
safe file name (``poses/<robot>.txt``) and MCAP topic segment.
"""

from __future__ import annotations

import re
from typing import Final

from . import limits
from .errors import ProtocolError

__all__ = [
    "ID_PATTERN",
    "RESERVED_ROBOT_IDS",
    "is_valid_id",
    "check_fleet_id",
    "check_robot_id",
]

#: What every robot and fleet id must fully match.
ID_PATTERN: Final[re.Pattern[str]] = re.compile(rf"[A-Za-z0-9_-]{{1,{limits.MAX_ID_LEN}}}")

#: Robot ids that would collide with server keys: ``pinnet/<fleet>/map/update`` sits where a
#: robot named "map" would publish, and the router ACL grants each robot its own
#: ``pinnet/<fleet>/<robot>/**``, so a robot "map" could forge map updates.
RESERVED_ROBOT_IDS: Final[frozenset[str]] = frozenset({"map"})


def _describe(value: object) -> str:
    """A bounded repr, so a hostile id cannot flood the logs through an error message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def is_valid_id(value: object) -> bool:
    """True if value is a str of 1-64 characters from [A-Za-z0-9_-]."""
    return isinstance(value, str) and ID_PATTERN.fullmatch(value) is not None


def check_fleet_id(value: object, where: str = "fleet") -> str:
    """Return value if it is a valid fleet id, else raise ProtocolError naming `where`."""
    if not isinstance(value, str):
        raise ProtocolError(f"{where}: expected a str id, got {type(value).__name__}")
    if ID_PATTERN.fullmatch(value) is None:
        raise ProtocolError(
            f"{where}: invalid id {_describe(value)}: use 1-{limits.MAX_ID_LEN} characters from [A-Za-z0-9_-]"
        )
    return value


def check_robot_id(value: object, where: str = "robot") -> str:
    """Like check_fleet_id, and also refuses the reserved robot ids (see RESERVED_ROBOT_IDS)."""
    check_fleet_id(value, where)
    if value in RESERVED_ROBOT_IDS:
        raise ProtocolError(f"{where}: {value!r} is reserved (it would collide with map keys)")
    return value  # type: ignore[return-value]  # checked to be str above
