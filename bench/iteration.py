"""Where an iteration's time goes: each RT process's per-frame arithmetic beside the plumbing around it.

``python -m bench.iteration [--conf FILE] [--calls 20000] [--loop-json run/.../bench/loop.json]``

Times, in this process and hot (median, p99, max of single calls, us): each process's per-frame
function (`wfs_step`, `matvec`, `ctrl_step`, dmcomb's take-and-sum), and the plumbing every
iteration adds: the seqlock read of the input, the write of each output (with and without a
history ring), a ``sem_post`` to one reader, the status tick, the checks before a frame. With
``--loop-json`` (written by scripts/bench.sh) it puts each process's measured iteration time in
the running loop beside its arithmetic: the plumbing, cold caches and wake-ups are the rest. Each
call timed here includes numba's dispatch from Python (~0.4 us), so the small parts are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import streams
from processes import ctrl, dmcomb, mvm, wfsproc
from rtc import config, optics
from rtc.config import controlled_modes, wfs_signals
from rtc.fast import core
from rtc.fast.bind import stand_in_drv, stand_in_in, stand_in_out
from rtc.fast.libc import sem_close_ptr, sem_open_ptr
from rtc.fast.prims import read_frame, tick, write_frame
from rtc.frame.wfs import Photometry


def timed(f, calls: int) -> dict:
    """median, p99, max (us) of single calls of ``f`` after a warm-up call."""
    f()
    t = np.empty(calls)
    for i in range(calls):
        a = time.perf_counter_ns()
        f()
        t[i] = time.perf_counter_ns() - a
    t /= 1e3
    return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}


def parts(conf, calls: int) -> dict:
    n, m, na = controlled_modes(conf), wfs_signals(conf), conf.optics.dm.actuators
    shape, dtype = tuple(conf.optics.detector.shape), np.dtype(conf.optics.detector.dtype)
    rng = np.random.default_rng(1)
    ts, st, none = np.zeros(2, np.int64), np.zeros(4, np.int64), np.zeros(1, np.int64)
    res = {}
    # per-frame arithmetic
    w = wfsproc.work(Photometry(optics.spot_masks(conf)).spots, int(np.prod(shape)), m)
    w.pv[:] = 1.0
    frame = rng.integers(0, 500, int(np.prod(shape))).astype(dtype)
    res["wfsproc: wfs_step"] = timed(lambda: wfsproc.wfs_step(w, frame), calls)
    v = mvm.work(n, m)
    v.cmat[:] = rng.normal(0, 1, v.cmat.shape)
    sig = rng.normal(0, 0.1, m).astype(np.float32)
    res["mvm: matvec"] = timed(lambda: mvm.matvec(v.cmat, sig, v.modeval), calls)
    c = ctrl.work(n, (na, na), np.zeros(512, np.int64))
    c.dmmodes[:] = rng.normal(0, 0.01, c.dmmodes.shape)
    c.pv[:] = 0.0
    c.pv[ctrl.P.loop], c.pv[ctrl.P.gain], c.pv[ctrl.P.leak] = 1.0, 0.2, 0.99
    c.pv[ctrl.P.stroke_um], c.pv[ctrl.P.divergence_rad] = 10.0, 3.0
    mv = rng.normal(0, 0.01, n).astype(np.float32)
    res["ctrl: ctrl_step"] = timed(lambda: ctrl.ctrl_step(c, mv, 0), calls)
    ins = [stand_in_in((na * na,), np.float32) for _ in range(8)]
    ch = dmcomb.Chans(tuple(i.hdr for i in ins), tuple(i.pay for i in ins))
    d = dmcomb.work(8, na * na, 10.0)
    x = rng.normal(0, 0.01, na * na).astype(np.float32)

    def comb():
        write_frame(ins[1].hdr, ins[1].pay, x, 5, 5, none, 0, ts)  # the loop channel moved
        dmcomb.take_channels(ch, d, st)
        dmcomb.sum_channels(d.buf, d.kinds, 255, 10.0, d.out)
    res["dmcomb: take + sum (incl. ctrl's write)"] = timed(comb, calls)
    # plumbing
    sizes = (("19 float32", m, 0), ("2500 float32", na * na, 0), ("2500 float32 + ring", na * na, 500))
    for label, size, hist in sizes:
        s = streams.create(f"benchit{id(res)}", (size,), np.float32, history=hist)
        try:
            hdr, pay = s.header_words(), s.payload_flat()
            y, buf = np.ones(size, np.float32), np.zeros(size, np.float32)
            res[f"write {label}"] = timed(lambda h=hdr, p=pay, y=y: write_frame(h, p, y, 5, 5, none, 0, ts), calls)
            res[f"read {label}"] = timed(lambda h=hdr, p=pay, b=buf: read_frame(h, p, b, st), calls)
            del hdr, pay
        finally:
            s.close()
            streams.remove(s.name)
    r = streams.Reader(streams.create("benchitsem", (1,), np.float32))
    try:
        ptr = sem_open_ptr(r.sem_name)
        sems = np.array([ptr], np.int64)
        o = stand_in_out((1,), np.float32)
        one = np.ones(1, np.float32)
        res["write 1 float32 + sem_post (no waiter)"] = timed(lambda: write_frame(o.hdr, o.pay, one, 5, 5, sems, 1, ts),
                                                               calls)
        sem_close_ptr(ptr)
    finally:
        r.streams[0].close()
        r.close()
        streams.remove("benchitsem")
    drv = stand_in_drv(core.new_ctl(0.2, 0), 2)
    res["status tick"] = timed(lambda: tick(drv.q, drv.ring_i, drv.ring_t, 1000, 0, 5), calls)
    outs = (stand_in_out((1,), np.float32),)
    cals = (stand_in_in((1,), np.int64).hdr,)
    res["checks (params, readers, calibration)"] = timed(lambda: core.checks(drv, outs, cals), calls)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conf", default=str(config.DEFAULT_CONF))
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--loop-json", default=None, help="loop.json of scripts/bench.sh: the in-loop iteration times")
    a = ap.parse_args(argv)
    conf = config.load(a.conf)
    res = parts(conf, a.calls)
    print(f"{'in process, hot (us)':44s} {'median':>8s} {'p99':>8s} {'max':>8s}")
    for k, s in res.items():
        print(f"  {k:42s} {s['median_us']:8.2f} {s['p99_us']:8.2f} {s['max_us']:8.2f}")
    if a.loop_json:
        loops = json.loads(open(a.loop_json).read())["loops"]
        for name, r in loops.items():
            print(f"\nin the running loop {name} (iteration median us, beside its hot parts):")
            for proc, key in (("wfsproc", "wfsproc: wfs_step"), ("mvm", "mvm: matvec"), ("ctrl", "ctrl: ctrl_step"),
                              ("dmcomb", "dmcomb: take + sum (incl. ctrl's write)")):
                it = r["iter_us"][proc]["median"]
                ar = res[key]["median_us"]
                print(f"  {proc:8s} {it:8.2f}  (its arithmetic {ar:.2f}; ratio {it / ar:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
