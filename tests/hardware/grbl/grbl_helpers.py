"""Helpers of the GRBL driver tests (the fixtures are in conftest.py)."""

import time

FAST = dict(banner_timeout_s=1.0, reply_timeout_s=1.0)  # driver timeouts short enough for tests


def eventually(predicate, timeout=5.0, message="condition never became true"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(message)


def jog_lines(fake):
    return [line for line in fake.received_lines() if line.startswith("$J=")]
