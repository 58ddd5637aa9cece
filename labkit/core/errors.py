"""The one exception base of the project.

Anything a user can cause (a missing file, a malformed CSV, an implausible unit) raises a
:class:`LabError` with a message that names the file, row or frame and says what to do.
Each package has its own subclass (``calib.CalibError``, ``chinet.ChiNetError``,
``eval.EvalError``) so a caller can tell where a problem arose, and every console command
catches this one type: it prints the message on one line and exits with code 2.
"""


class LabError(Exception):
    """A problem with the user's input or data, explained in the message."""
