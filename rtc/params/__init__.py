"""Parameter and status blocks: what each RT process publishes in shared memory.

A process declares its parameters once, as a table of ``Param`` rows, creates a
``ParamBlock`` and a ``StatusBlock``, and reads ``pb.values()`` whenever ``pb.version``
changes. Any other process (the zenoh gateway, the CLI, tests) opens them by
``(loop, proc)`` alone.
"""

from rtc.params.block import ParamBlock
from rtc.params.errors import ParamError
from rtc.params.param import Param
from rtc.params.segment import list_processes, remove_blocks
from rtc.params.status import STATES, StatusBlock

__all__ = ["Param", "ParamBlock", "StatusBlock", "ParamError", "STATES", "list_processes", "remove_blocks"]
