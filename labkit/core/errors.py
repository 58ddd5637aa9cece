"""The one exception base of the project.

Anything a user can cause (a missing file, a malformed CSV, an implausible unit) raises a
:class:`LabError` with a message that names the file, row or frame and says what to do.
Each package has its own subclass (``calib.CalibError``, ``chinet.ChiNetError``,
``eval.EvalError``) so a caller can tell where a problem arose, and every console command
catches this one type: it prints the message on one line and exits with code 2.
"""

from __future__ import annotations


class LabError(Exception):
    """A problem with the user's input or data, explained in the message."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a step that writes sequence by sequence; the message says which
    sequences were updated and which keep their old outputs.  Exit code 130, as Ctrl-C."""

    @classmethod
    def after(cls, done: list[str], todo: list[str]) -> Interrupted:
        rest = [s for s in todo if s not in done]
        return cls(f"sequences updated: {', '.join(done) or 'none'}; not updated (old "
                   f"outputs intact): {', '.join(rest) or 'none'}")
