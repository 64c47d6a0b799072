"""Waiting on a condition in a test: poll it until it holds or a bound passes (every test loop is bounded).

One helper for the Zenoh, ground-station and real-time tests, which used to carry a copy each."""
from __future__ import annotations

import time
from typing import Callable


def wait_until(pred: Callable[[], bool], timeout: float = 5.0, poll_s: float = 0.02) -> bool:
    """True as soon as pred() holds; False if it still does not after `timeout` seconds (checked once more
    at the end, so a condition that became true during the last sleep is not missed)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll_s)
    return pred()
