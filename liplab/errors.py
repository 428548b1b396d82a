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
