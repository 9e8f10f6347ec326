"""``python -m koopman_place``: the ``koopman-place`` command line (see :mod:`koopman_place.cli`)."""

from .cli import main

raise SystemExit(main())
