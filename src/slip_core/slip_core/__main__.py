"""``python -m slip_core`` is the ``slip`` command."""

import sys

from slip_core.cli import main

sys.exit(main())
