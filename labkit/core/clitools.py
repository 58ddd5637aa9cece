"""What every console command of the project shares: logging to stderr and one-line errors."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Sequence

from labkit.core.errors import LabError


def configure_logging(verbose: bool = False) -> None:
    """Warnings (and info with --verbose) go to stderr as 'level: message'."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s", stream=sys.stderr, force=True)


def run_cli(prog: str, main: Callable[[Sequence[str] | None], int],
            argv: Sequence[str] | None = None) -> int:
    """Run ``main(argv)``.  A :class:`LabError` (any package's) or an operating-system error
    (a read-only folder, a full disk) prints one line and gives exit code 2; Ctrl-C 130."""
    try:
        return int(main(argv) or 0)
    except LabError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = e.filename or "an operating-system call"
        reason = e.strerror or (os.strerror(e.errno) if e.errno else str(e))
        print(f"{prog}: error: {where}: {reason}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"{prog}: interrupted" + (f"; {e}" if str(e) else ""), file=sys.stderr)
        return 130
