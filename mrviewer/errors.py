"""Errors that the command line turns into one clear line on stderr and exit code 2.

Owns the error types (:class:`InputError`, :class:`GLUnavailableError`) and the rule that a message is one
printable line (:func:`printable`); a leaf, it imports nothing of mrviewer.
"""
from __future__ import annotations

#: Longest message kept whole; longer ones keep their head and tail around an ellipsis.
MAX_MESSAGE = 2000


def printable(text) -> str:
    """``text`` with every non-printable character escaped as ``repr`` writes it.

    Control bytes copied from a file (``\\x1b[31m``, ``\\x00``), newlines and other
    unprintable code points become ``\\x1b``, ``\\x00``, ``\\n``..., so a message stays
    one line and cannot drive the terminal. Printable text (accents included) is kept.
    """
    s = str(text)
    if s.isprintable():
        return s
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in s)


def _shorten(s: str, limit: int = MAX_MESSAGE) -> str:
    if len(s) <= limit:
        return s
    tail = limit // 4
    return f"{s[:limit - tail - 5]} ... {s[-tail:]}"


class InputError(Exception):
    """Bad input from the user: an unreadable file, an absurd header, an unknown preset...

    The message must name the file (or option) and say what to do about it; the CLI prints
    ``mrviewer: error: <message>`` and exits with status 2, without a traceback. The
    message is made safe here, for every raiser: non-printable characters are escaped
    (:func:`printable`) and an absurdly long message is shortened.
    """

    def __init__(self, message="", *args) -> None:
        super().__init__(_shorten(printable(message)), *args)


class GLUnavailableError(InputError):
    """No usable OpenGL 3.3 context (EGL headless or a window) could be created."""
