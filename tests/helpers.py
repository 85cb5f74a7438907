"""Small helpers shared by the loopback tests."""

import threading
import time


def wait_until(predicate, timeout_s=2.0):
    """Poll predicate until it is true or timeout_s passes; returns whether it became true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def free_udp_port():
    """A UDP port on 127.0.0.1 that was free a moment ago (for a peer that binds it itself)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Collector:
    """A link's message callback that keeps (message, sender) pairs, thread-safe."""

    def __init__(self):
        self.items = []
        self.lock = threading.Lock()

    def __call__(self, msg, addr):
        with self.lock:
            self.items.append((msg, addr))

    def types(self):
        with self.lock:
            return [m.get_type() for m, _ in self.items]

    def xs(self):
        """x of every LOCAL_POSITION_NED, in arrival order."""
        with self.lock:
            return [m.x for m, _ in self.items if m.get_type() == "LOCAL_POSITION_NED"]
