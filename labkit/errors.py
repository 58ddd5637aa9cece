"""The one exception type of the labkit package.

Anything a user can cause (a missing file, a malformed CSV, an implausible unit) raises
:class:`LabkitError` with a message that names the file, row or frame and says what to do.
The CLI prints that message on one line and exits non-zero; nothing else is caught.
"""


class LabkitError(Exception):
    """A problem with the user's input or data, explained in the message."""
