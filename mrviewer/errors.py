"""Errors that the command line turns into one clear line on stderr and exit code 2."""


class InputError(Exception):
    """Bad input from the user: an unreadable file, an absurd header, an unknown preset...

    The message must name the file (or option) and say what to do about it; the CLI prints
    ``mrviewer: error: <message>`` and exits with status 2, without a traceback.
    """


class GLUnavailableError(InputError):
    """No usable OpenGL 3.3 context (EGL headless or a window) could be created."""
