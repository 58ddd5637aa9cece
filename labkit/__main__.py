"""``python -m labkit``: the ``labkit`` command."""

from labkit.apps.cli import main

raise SystemExit(main())
