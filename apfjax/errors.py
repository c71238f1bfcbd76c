"""The one error type users see for bad input: a file, a field and what is wrong."""

from __future__ import annotations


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
        super().__init__(": ".join(parts + [message]))

    def located(self, source: str) -> "InputError":
        """The same error, attributed to ``source`` where it had none."""
        if self.source:
            return self
        return InputError(self.detail, source=source, field=self.field)
