"""Fixtures shared by the tests that run inside the VM tier on a real vcan0."""
from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest

CHANNEL = "vcan0"


@pytest.fixture
def link_up() -> Iterator[None]:
    """Every test starts and ends with vcan0 up, even if one fails while it is down."""
    subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True, timeout=10)
    yield
    subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True, timeout=10)
