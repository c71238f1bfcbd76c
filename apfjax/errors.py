"""The errors users see: bad input (exit status 2) and a failed write (exit status 1).

Both carry one-line messages of the form ``SOURCE: FIELD: what is wrong``, with any
quoted value cut to a readable length (a 40 MB obstacle list is not repeated).
"""

from __future__ import annotations

MAX_MESSAGE = 600  # characters; longer messages keep their head and tail
MAX_QUOTED = 80  # characters of a quoted value


def short(value, limit: int = MAX_QUOTED) -> str:
    """``repr(value)`` cut to ``limit`` characters, saying how long it was.

    Never formats the whole of a huge value: containers are cut before ``repr``.
    """
    if isinstance(value, (list, tuple)) and len(value) > 8:
        head = repr(type(value)(value[:4]))[:-1]
        text = f"{head}, ... {len(value):,} items]" if isinstance(value, list) else f"{head}, ... {len(value):,} items)"
        return text if len(text) <= limit else text[: limit - 1] + "…"
    if isinstance(value, dict) and len(value) > 8:
        return f"{{... {len(value):,} keys}}"
    if isinstance(value, str) and len(value) > limit:
        return repr(value[: limit - 12]) + f"… ({len(value):,} characters)"
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 200:
        return f"an integer of about {int(value.bit_length() * 0.30103):,} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def one_line(text: str, limit: int = MAX_MESSAGE) -> str:
    """``text`` on one line (control characters shown escaped) and at most ``limit`` long."""
    text = str(text)
    keep = limit // 2 - 3
    if len(text) > limit:  # cut before escaping: a message may quote megabytes
        text = f"{text[:keep]} ... {text[-keep:]}"
    text = "".join(ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in text)
    if len(text) > limit:
        text = f"{text[:keep]} ... {text[-keep:]}"
    return text


class InputError(ValueError):
    """Bad user input: a malformed file, an impossible value, a start inside an obstacle.

    The message is one line: ``SOURCE: FIELD: what is wrong``. ``source`` is the file
    (or ``--flag`` / ``Params``) the value came from, ``field`` the key inside it.
    The command line turns it into exit status 2.
    """

    def __init__(self, message: str, *, source: str | None = None, field: str | None = None):
        self.source = source
        self.field = field
        self.detail = message
        parts = [str(s) for s in (source, field) if s]
        super().__init__(one_line(": ".join(parts + [message])))

    def located(self, source: str) -> "InputError":
        """The same error, attributed to ``source`` where it had none."""
        if self.source:
            return self
        return InputError(self.detail, source=source, field=self.field)


class OutputError(RuntimeError):
    """A file could not be written (a full disk, a read-only folder, a path that is a
    folder): ``PATH: cannot write (the system's reason)``. Nothing half-written is left
    under the final name, and the temporary file is removed. The command line turns it
    into exit status 1; a sweep interrupted by it completes with ``--resume``."""

    def __init__(self, path, cause: BaseException | str, action: str = "cannot write"):
        self.path = str(path)
        reason = cause if isinstance(cause, str) else (getattr(cause, "strerror", None) or str(cause) or type(cause).__name__)
        super().__init__(one_line(f"{path}: {action} ({reason})"))

    def __reduce__(self):  # the same message after a trip through pickle (from a worker process)
        return _output_error, (self.path, str(self))


def _output_error(path: str, message: str) -> "OutputError":
    exc = OutputError.__new__(OutputError)
    RuntimeError.__init__(exc, message)
    exc.path = path
    return exc


class SweepError(RuntimeError):
    """A sweep that could not finish for a reason other than bad input or a failed
    write (non-finite numbers in a chunk, a Ray task that kept failing). One line."""
