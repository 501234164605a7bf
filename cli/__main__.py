"""``python -m vsplan.cli``."""

import sys

from vsplan.cli import main

sys.exit(main())
