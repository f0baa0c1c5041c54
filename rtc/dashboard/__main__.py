"""``python -m rtc.dashboard``: see `rtc.dashboard.server.main`."""

import sys

from rtc.dashboard.server import main

sys.exit(main())
