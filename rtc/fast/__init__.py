"""Compiled wait-work-post loops of the RT processes (conf ``loop.fast_path``; docs/performance.md).

Each process module here (`wfsproc`, `mvm`, `ctrl`, `dmcomb`) holds one ``numba.njit(nogil=True)``
function that waits on the input semaphore (libc ``sem_clockwait``), reads the input with the
stream seqlock, does the frame's work, writes and posts the outputs and ticks the status block,
frame after frame, and returns to Python only when Python must act (`rtc.fast.core` codes), plus
the Python ``run`` that drives it. `prims` holds the compiled primitives, `bind` the numpy views
of the shared segments, `driver` the shared Python handling.
"""
