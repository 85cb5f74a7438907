"""Small helpers shared by the loopback tests."""

import time


def wait_until(predicate, timeout_s=2.0):
    """Poll predicate until it is true or timeout_s passes; returns whether it became true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False
