"""The forms of the names that cross the network: run names, actor ids and session ids."""

from __future__ import annotations

import re

ID_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"  # run names and actor ids, everywhere
SESSION_PATTERN = r"^[0-9a-f]{16}$"  # a service's session id (``Service.session_id``)
_ID = re.compile(ID_PATTERN)


def is_id(name: object) -> bool:
    """Whether ``name`` is a valid run name or actor id (``ID_PATTERN``)."""
    return isinstance(name, str) and bool(_ID.match(name))


def check_id(name: str, what: str = "name") -> str:
    """``name`` if it is a valid id, else ValueError naming the rule."""
    if not is_id(name):
        raise ValueError(f"{what} {str(name)[:80]!r}: use 1 to 64 letters, digits, '_' and '-'")
    return name
