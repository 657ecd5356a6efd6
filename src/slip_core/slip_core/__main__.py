"""``python -m slip_core`` is the ``slip`` command."""

import sys

from slip_core.cli.main import main

sys.exit(main())
