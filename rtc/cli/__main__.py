"""``python -m rtc.cli`` runs the ``rtc`` command line."""

import sys

from rtc.cli import main

sys.exit(main())
