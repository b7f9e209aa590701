"""Shared check: a function releases the GIL while it runs."""

from __future__ import annotations

import threading
import time


def assert_releases_the_gil(fn, args, min_seconds: float = 0.005) -> None:
    """A Python loop on the main thread keeps running while ``fn(*args)`` runs on another."""
    th = threading.Thread(target=fn, args=args)
    count = 0
    th.start()
    t0 = time.perf_counter()
    while th.is_alive():
        count += 1
    assert time.perf_counter() - t0 > min_seconds and count > 1000
