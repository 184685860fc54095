"""Waiting in the tests that run real processes: the one helper they share."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import pytest


def wait_until(check: Callable[[], Any], timeout_s: float, what: str, every: float = 0.5) -> Any:
    """``check()``'s first truthy value within ``timeout_s``, else a failure naming ``what``
    (``check`` runs every ``every`` s, and once more at the end)."""
    end = time.monotonic() + timeout_s
    while True:
        got = check()
        if got:
            return got
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(every)
