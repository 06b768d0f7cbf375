"""``python -m arc_servo.cli``: the same as the ``arc-servo`` command."""

import sys

from . import main

sys.exit(main())
