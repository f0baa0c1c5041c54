"""mvm: the reconstructor, ``modeval = cmat @ wfssig``.

Per frame (compiled, `mvm_loop`): wait for ``{loop}_wfssig``, reconstruct the modal residual
with the control matrix, write ``{loop}_modeval`` with the camera frame's source stamp. A new
control matrix written to ``{loop}_cmat`` is taken between two frames (never while a frame is
being reconstructed); a matrix that is not finite is refused and the old one kept.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rtc.config import controlled_modes, wfs_signals
from rtc.fast import core
from rtc.fast.bind import slots, stand_in_drv, stand_in_in, stand_in_out
from rtc.fast.core import C_CAL, R_CALIB, R_DRY, R_FRAME
from rtc.fast.driver import Runner
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name

PARAMS = (
    Param("nmodes", 5, min=1, max=2500, readonly=True, doc="reconstructed modes (rows of cmat)"),
    Param("cmat_updates", 0, min=0, max=2**53, readonly=True, doc="control matrices taken so far"),
)
EXTRAS = ("residual_rms", "cmat_rejected")
X = slots(EXTRAS)


class Work(NamedTuple):
    """mvm's per-frame buffers."""

    cmat: np.ndarray     # float32 (nmodes, nsig): the matrix in use
    modeval: np.ndarray  # float32 (nmodes,): the frame's result


@numba.njit(nogil=True, cache=True)
def matvec(cmat, sig, out):
    """``out = cmat @ sig`` (float64 accumulation, cast to out's dtype)."""
    n, m = cmat.shape
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += np.float64(cmat[i, j]) * sig[j]
        out[i] = acc


@numba.njit(nogil=True, cache=True)
def mvm_loop(drv, inp, outs, cals, w):
    """Frames until Python must act; returns a `rtc.fast.core` code."""
    if drv.ctl[core.C_DRY] != 0:
        return R_DRY
    while True:
        r = core.begin(drv, inp, outs, cals)
        if r != R_FRAME:
            return r
        matvec(w.cmat, inp.buf, w.modeval)
        core.post(drv, outs[0], w.modeval)
        drv.ex[X.residual_rms] = core.rms(w.modeval)
        r = core.finish(drv)
        if r != R_FRAME:
            return r


def work(nmodes: int, nsig: int) -> Work:
    """mvm's work bundle (the process and the warm-up build it here)."""
    return Work(np.zeros((nmodes, nsig), np.float32), np.zeros(nmodes, np.float32))


def warm(conf) -> None:
    """Compile `mvm_loop` for ``conf`` on stand-in bundles (`rtc.fast.warm`)."""
    n, m = controlled_modes(conf), wfs_signals(conf)
    ctl = core.new_ctl(0.2, 0)
    ctl[core.C_DRY] = 1
    assert mvm_loop(stand_in_drv(ctl, len(EXTRAS)), stand_in_in((m,), np.float32),
                    (stand_in_out((n,), np.float32),), (stand_in_in((1,), np.int64).hdr,), work(n, m)) == R_DRY


def main(argv=None) -> int:
    rt = RTProcess("mvm", PARAMS, argv, extra=EXTRAS, initial=lambda c: {"nmodes": controlled_modes(c)},
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    n, m = controlled_modes(conf), wfs_signals(conf)
    wfssig = rt.open_input(stream_name(conf, "wfssig"), (m,), np.float32)
    cmat_s = rt.open_or_create(stream_name(conf, "cmat"), (n, m), np.float32)
    out = rt.create_output(stream_name(conf, "modeval"), (n,), np.float32)
    run = Runner(rt, wfssig, [out])
    w = work(n, m)
    incoming = np.zeros_like(w.cmat)
    counts = {"updates": 0, "rejected": 0}
    run.watch(cmat_s)

    def take_cmat():  # between frames: take the new matrix whole, or not at all
        run.ctl[C_CAL] = cmat_s.cnt
        stamp = cmat_s.read_into(incoming)
        if np.isfinite(incoming).all():
            w.cmat[...] = incoming
            counts["updates"] += 1
            rt.params.set_internal("cmat_updates", counts["updates"])
        else:
            counts["rejected"] += 1
            rt.status.set_extra("cmat_rejected", counts["rejected"])
            rt.log.error("refused control matrix #%d: it holds non-finite values; keeping the old one", stamp.cnt)

    def params():  # only read-only parameters: nothing to load
        run.ctl[core.C_PVER] = rt.params.version

    def args():
        return run.drv, run.inp, run.outs, run.cals, w

    params()
    take_cmat()
    run.compile(mvm_loop, args())
    rt.running_now()
    run.serve("mvm", mvm_loop, args, {core.R_PARAMS: params, R_CALIB: take_cmat})
    out.close()
    cmat_s.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "mvm"))
