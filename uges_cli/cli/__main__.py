"""``python -m uges_cli.cli``: the same as the ``uges`` command."""

import sys

from uges_cli.cli import main

sys.exit(main())
