"""What every console command of the project shares: logging to stderr and one-line errors."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence

from labkit.errors import LabkitError


def configure_logging(verbose: bool = False) -> None:
    """Warnings (and info with --verbose) go to stderr as 'prog: level: message'."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s", stream=sys.stderr, force=True)


def run_cli(prog: str, main: Callable[[Sequence[str] | None], int],
            argv: Sequence[str] | None = None,
            errors: tuple[type[BaseException], ...] = (LabkitError,)) -> int:
    """Run ``main(argv)``; a user error prints one line and gives exit code 2, Ctrl-C 130."""
    try:
        return int(main(argv) or 0)
    except errors as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
