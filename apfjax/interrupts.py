"""Ctrl-C and ``kill`` at any moment: exit at once and cleanly, never mid-teardown.

A ``KeyboardInterrupt`` raised while XLA compiles can leave JAX half-initialised, and
the interpreter's teardown then crashes (exit 139 was seen 3 s into a sweep); and
Python runs its signal handlers only between bytecodes of the main thread, which may sit
in a long C call (a compile, a kernel, an ``open`` of a FIFO). So the command line has
Python's C-level handler write each SIGINT / SIGTERM to a pipe (``signal.set_wakeup_fd``;
it does so in whatever thread the signal lands) and a thread of its own waits on that
pipe: on a signal it takes the rename lock (no file is half-renamed), removes the
temporaries of writes in progress, prints one line and ends the process with
``os._exit`` (130 for SIGINT, 143 for SIGTERM). Every file apfjax writes is renamed into
place whole, so what is left is exactly what a kill leaves, which ``--resume`` completes.

Not for the Ray executor, whose driver shuts its Ray instance down on an ordinary
KeyboardInterrupt.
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
_children: set = set()  # worker processes (subprocess.Popen) to end first, so that none writes after this process
CHILD_GRACE_S = 2.0


def add_child(proc) -> None:
    """End ``proc`` (a ``subprocess.Popen`` that handles SIGTERM as this module does)
    before this process ends on an interrupt."""
    _children.add(proc)


def remove_child(proc) -> None:
    _children.discard(proc)


def _end_children() -> None:
    for proc in list(_children):
        try:
            proc.send_signal(signal.SIGTERM)
        except OSError:
            pass
    for proc in list(_children):
        try:
            proc.wait(timeout=CHILD_GRACE_S)
        except Exception:  # noqa: BLE001 (a child that does not end in time is killed)
            try:
                proc.kill()
            except OSError:
                pass


def set_message(text: str | None) -> None:
    """The line printed on an interrupt (for example how to resume); None prints nothing."""
    global _message
    _message = text


def _finish(sig: int) -> None:
    _end_children()  # they remove their own temporaries; none writes after this process
    files.REPLACING.acquire(timeout=10)  # let a rename in progress finish; never released
    try:
        files.remove_live_temporaries()
        if _message is not None:
            sys.stderr.write(_message + "\n")
            sys.stderr.flush()
    finally:
        os._exit(128 + sig)


def _wait(fd: int) -> None:
    while True:
        data = os.read(fd, 1)
        if data and data[0] in SIGNALS:
            _finish(data[0])


def _handler(signum, frame) -> None:
    _finish(signum)  # the main thread got there first


def install() -> bool:
    """Handle SIGINT / SIGTERM as above. Call from the main thread of the command line.
    Returns False where signals cannot be handled so (not the main thread)."""
    global _installed
    if _installed:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    for sig in SIGNALS:
        signal.signal(sig, _handler)
    signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    threading.Thread(target=_wait, args=(read_end,), name="apfjax-interrupt", daemon=True).start()
    _installed = True
    return True
