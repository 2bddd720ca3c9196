"""``python -m heform`` is the ``heform`` command."""

import sys

from heform.cli import main

sys.exit(main())
