"""Errors that reach the user as one clear line.

Every anticipated failure (bad input, missing files, a solve that cannot be
done) raises :class:`LiplabError` with a message that names the file, the frame
or the constraint concerned. The CLI prints it as ``liplab: error: <message>``
and exits with status 2; it never shows a traceback for these.
"""


class LiplabError(Exception):
    """A failure the user can act on; ``str(err)`` is a single line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class InputError(LiplabError, ValueError):
    """Input data (files, arrays, parameters) is missing, malformed or inconsistent.

    Also a :class:`ValueError`, as scikit-learn and numpy code expects of bad input (the regressors
    are scikit-learn estimators)."""


class SolveError(LiplabError):
    """A numerical solve could not be done (singular system, missing constraint)."""


class _Interrupt:
    """Whether the CLI received Ctrl-C or SIGTERM. The signal becomes a KeyboardInterrupt wherever Python
    happens to be; inside a library (an import, a C extension calling back) it can come out as another
    exception, so code that catches exceptions to retry or to carry on asks :func:`interrupted` first."""

    requested = False


def request_interrupt(signum=None, frame=None):
    """Signal handler of the CLI for SIGINT and SIGTERM."""
    _Interrupt.requested = True
    raise KeyboardInterrupt


def interrupted() -> bool:
    return _Interrupt.requested


def reset_interrupt() -> None:
    _Interrupt.requested = False
