"""The loop's processes, one module each, run as ``python -m processes.NAME --conf FILE``.

Importing this package pins every math library to one thread before numpy loads: with six
processes on a small machine, BLAS worker threads that spin while waiting for work would starve
the loop.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
