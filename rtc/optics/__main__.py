"""``python -m rtc.optics build --conf FILE``."""

import sys

from rtc.optics.cli import main

sys.exit(main())
