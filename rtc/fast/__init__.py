"""The skeleton of the RT processes' compiled loops (docs/performance.md).

Each RT process (`processes.camsim`, `wfsproc`, `mvm`, `ctrl`, `dmcomb`) holds its per-frame
function and its loop, one ``numba.njit(nogil=True)`` function that waits on the input semaphore
(libc ``sem_clockwait``), reads the input with the stream seqlock, does the frame's work, writes
and posts the outputs and ticks the status block, frame after frame, and returns to Python only
when Python must act. Here is what they share: `prims` (clock, semaphores, seqlock read and
write, status tick), `core` (the control words, return codes and the steps of a frame), `bind`
(the bundles: numpy views of streams and blocks), `driver` (the one Python driver and its shared
handlers), `warm` (compiling every loop ahead of a start).

For debugging in Python, ``NUMBA_DISABLE_JIT=1`` runs the same code interpreted (slowly: a
process then keeps up only at low rates).
"""
