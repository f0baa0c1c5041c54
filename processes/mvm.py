"""mvm: the reconstructor, ``modeval = cmat @ wfssig``.

A new control matrix written to ``{loop}_cmat`` is copied in between two frames (never while a
frame is being reconstructed); a matrix that is not finite is refused and the old one kept.
"""

from __future__ import annotations

import time

import numpy as np

import streams
from rtc.config import controlled_modes
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name

NPORTS = 19

PARAMS = (
    Param("nmodes", 5, min=1, max=2500, readonly=True, doc="reconstructed modes (rows of cmat)"),
    Param("cmat_updates", 0, min=0, max=2**53, readonly=True, doc="control matrices taken so far"),
)


def main(argv=None) -> int:
    rt = RTProcess("mvm", PARAMS, argv, extra=("residual_rms", "cmat_rejected"),
                   initial=lambda c: {"nmodes": controlled_modes(c)},
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    n = controlled_modes(conf)
    wfssig = rt.open_input(stream_name(conf, "wfssig"), (NPORTS,), np.float32)
    cmat_s = rt.open_or_create(stream_name(conf, "cmat"), (n, NPORTS), np.float32)
    out = streams.create(stream_name(conf, "modeval"), (n,), np.float32,
                         history=rt.history(stream_name(conf, "modeval")))
    reader = streams.Reader(wfssig)

    sig = np.zeros(NPORTS, np.float32)
    cmat = np.zeros((n, NPORTS), np.float32)
    incoming = np.zeros_like(cmat)
    modeval = np.zeros(n, np.float32)
    cmat_cnt = -1
    counts = {"updates": 0, "rejected": 0}
    np.dot(cmat, sig, out=modeval)  # warm-up

    def take_cmat():  # between frames: take the new matrix whole, or not at all
        stamp = cmat_s.read_into(incoming)
        if np.isfinite(incoming).all():
            cmat[...] = incoming
            counts["updates"] += 1
            rt.params.set_internal("cmat_updates", counts["updates"])
        else:
            counts["rejected"] += 1
            rt.status.set_extra("cmat_rejected", counts["rejected"])
            rt.log.error("refused control matrix #%d: it holds non-finite values; keeping the old one", stamp.cnt)

    if conf.loop.fast_path:  # the same loop, compiled (rtc/fast/mvm.py)
        from rtc.fast import mvm as fast

        fast.run(rt, reader, wfssig, cmat_s, out, sig, cmat, modeval, take_cmat)
    else:
        rt.running_now()
    while rt.alive:
        res = reader.wait(0.2)
        if res.status != streams.OK:
            rt.input_gap(reader, res)
            continue
        rt.input_back()
        t0 = time.monotonic_ns()
        if cmat_s.cnt != cmat_cnt:
            cmat_cnt = cmat_s.cnt
            take_cmat()
        stamp = wfssig.read_into(sig)
        np.dot(cmat, sig, out=modeval)
        out.write(modeval, source_cnt=stamp.source_cnt, source_time_ns=stamp.source_time_ns)
        rt.status.tick(time.monotonic_ns() - t0, missed=res.missed)
    reader.close()
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "mvm"))
