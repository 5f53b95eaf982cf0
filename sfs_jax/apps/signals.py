"""SIGINT and SIGTERM, answered at once in any phase of a command (a compile, a solve, writing):
the partly written output folder is removed and the process exits 130 or 143 (128 + the
signal's number, the shell's convention).

This module imports only the output folder's bookkeeping (:mod:`sfs_jax.outputs.folder`,
standard library), so that the console script installs the handlers before anything heavy.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading

from ..outputs.folder import remove_partial_outputs

__all__ = ["SIGNAL_STATUS", "exit_on_signals"]

#: the exit status of each handled signal
SIGNAL_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _exit_now(signum: int) -> None:
    """The end of a run stopped by a signal: remove partial outputs, say so, and exit without
    the interpreter's teardown (XLA's compile threads may still be running; tearing the
    interpreter down under them is what crashed with SIGSEGV)."""
    remove_partial_outputs()
    print(f"sfs-jax: {signal.Signals(signum).name}: stopped; nothing was written", file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(SIGNAL_STATUS[signum])


def exit_on_signals() -> None:
    """Answer SIGINT and SIGTERM at once, in any phase.

    Python runs a signal handler only between bytecodes of the main thread, which may sit in
    an XLA compile for a minute.  The C-level handler also writes the signal's number to a
    socket (``signal.set_wakeup_fd``); a thread waiting on that socket ends the process.  For
    the console script only: it ends the process, so a library or a test must not install it."""
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    for signum in SIGNAL_STATUS:
        signal.signal(signum, lambda *_: None)  # the wakeup byte carries it; the thread acts

    def watch(sockets=(reader, writer)):  # holds the writer open: the handler writes to its number
        while True:
            for signum in sockets[0].recv(64):
                if signum in SIGNAL_STATUS:
                    _exit_now(signum)

    threading.Thread(target=watch, name="sfs-jax-signals", daemon=True).start()
