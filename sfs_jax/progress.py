"""Progress of long calls that print nothing themselves: a compiled solve is one XLA call (its LM
steps are not visible until it returns), and an XLA compile can take a minute.  A background
thread logs the elapsed time every few seconds through the package logger (``sfs_jax``: shown
by ``sfs-jax`` unless ``--quiet``), and stops as soon as the call returns."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

__all__ = ["PROGRESS_INTERVAL_S", "with_progress"]

#: seconds between two progress lines of one call (no line for calls shorter than this)
PROGRESS_INTERVAL_S = 15.0

notices = logging.getLogger("sfs_jax")


def with_progress(fn: Callable, label: str, interval: float = PROGRESS_INTERVAL_S, log: Callable | None = None):
    """``fn()``, with ``"  LABEL: N s so far"`` logged every ``interval`` seconds until it returns
    (or raises).  ``log`` default: the package logger's info."""
    log = notices.info if log is None else log
    done = threading.Event()
    t0 = time.perf_counter()

    def report():
        while not done.wait(interval):
            log(f"  {label}: {time.perf_counter() - t0:.0f} s so far")

    thread = threading.Thread(target=report, name="sfs_jax-progress", daemon=True)
    thread.start()
    try:
        return fn()
    finally:
        done.set()
        thread.join()
