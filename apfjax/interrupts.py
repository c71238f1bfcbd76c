"""Ctrl-C and ``kill`` at any moment: exit at once and cleanly, never mid-teardown.

A ``KeyboardInterrupt`` raised while XLA compiles can leave JAX half-initialised, and
the interpreter's teardown then crashes (exit 139 was seen 3 s into a sweep). So the
command line blocks SIGINT and SIGTERM in the main thread before JAX starts (threads
made later, XLA's among them, inherit the block) and waits for them in a thread of its
own (a signal that reaches a thread started earlier runs the same code from Python's
handler in the main thread): on a signal it takes the rename lock (no file is half-renamed), removes the
temporaries of writes in progress, prints one line and ends the process with
``os._exit`` (130 for SIGINT, 143 for SIGTERM). Every file apfjax writes is renamed into
place whole, so what is left is exactly what a kill leaves, which ``--resume`` completes.

Only for work that starts no child processes (they would inherit the block): the Ray
executor keeps Python's ordinary KeyboardInterrupt.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

from apfjax import files

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_message = "apfjax: interrupted"
_installed = False


def set_message(text: str) -> None:
    """The line printed on an interrupt (for example how to resume)."""
    global _message
    _message = text


def _finish(sig: int) -> None:
    files.REPLACING.acquire(timeout=10)  # let a rename in progress finish; never released
    try:
        files.remove_live_temporaries()
        sys.stderr.write(_message + "\n")
        sys.stderr.flush()
    finally:
        os._exit(128 + sig)


def _wait() -> None:
    _finish(signal.sigwait(SIGNALS))


def _handler(signum, frame) -> None:
    # A signal delivered to a thread that started before the block (``import jax``
    # starts one) reaches Python's handler, which runs in the main thread.
    _finish(signum)


def install() -> bool:
    """Block SIGINT / SIGTERM in this (the main) thread and handle them in a waiting thread.
    Call before JAX starts. Returns False where signals cannot be handled so (no
    ``pthread_sigmask``, or not the main thread)."""
    global _installed
    if _installed:
        return True
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        return False
    for sig in SIGNALS:
        signal.signal(sig, _handler)
    signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    threading.Thread(target=_wait, name="apfjax-interrupt", daemon=True).start()
    _installed = True
    return True
