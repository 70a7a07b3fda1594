"""``python -m gateway.cli``: the same as the ``sungate`` console script."""

import sys

from gateway.cli.app import main

sys.exit(main())
