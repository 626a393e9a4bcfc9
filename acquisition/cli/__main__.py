"""``python -m acquisition.cli``: the ``ulaop`` command."""

import sys

from acquisition.cli import main

sys.exit(main())
