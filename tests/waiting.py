"""Waiting on a real cluster in the tests that run one (compose, Slurm)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import pytest


def wait_for(what: str, check: Callable[[], Any], timeout: float, every: float = 1.0) -> Any:
    """``check()``'s first truthy value within ``timeout`` s, else a failure naming ``what``."""
    end = time.monotonic() + timeout
    while True:
        got = check()
        if got:
            return got
        if time.monotonic() > end:
            pytest.fail(f"after {timeout:.0f} s: {what}")
        time.sleep(every)
