"""dmcomb: sums the DM channels ``dm{NN}disp00..07`` into ``dm{NN}disp``.

One semaphore is registered on all eight channels, so a write to any of them wakes dmcomb at once
(never a poll). The sum is clipped to the stroke; a channel holding a non-finite value is left out
of the sum and reported, so nothing non-finite or beyond the stroke ever reaches the DM. The output
carries the source stamp of the loop channel (01) when it triggered the update, which makes the
end-to-end latency (camera frame -> DM) readable here.
"""

from __future__ import annotations

import time

import numpy as np

import streams
from rtc.frame.dm import ChannelSum
from rtc.params import Param
from rtc.runtime.proc import NCHANNELS, RTProcess, dm_channel, dm_output, run_main

LOOP_CHANNEL = 1

PARAMS = (
    Param("enabled", 255, min=0, max=255, doc="bit mask of the channels summed (bit c = channel c)"),
)


def main(argv=None) -> int:
    rt = RTProcess("dmcomb", PARAMS, argv,
                   extra=("latency_us", "latency_us_median", "latency_us_p99", "bad_channels", "clipped"),
                   description=__doc__.splitlines()[0])
    conf = rt.conf
    shape = (conf.optics.dm.actuators,) * 2
    stroke = conf.optics.dm.stroke_um
    chans = [rt.open_or_create(dm_channel(conf, c), shape, np.float32) for c in range(NCHANNELS)]
    out = rt.open_or_create(dm_output(conf), shape, np.float32)  # readers keep their handles across a restart
    reader = streams.Reader(chans)
    comb = ChannelSum(NCHANNELS, shape, stroke)
    comb.warmup()
    lat = np.zeros(1000, np.float64)
    nlat = 0
    loop_cnt = chans[LOOP_CHANNEL].cnt
    p = rt.params.values()
    version = rt.params.version
    out.write(comb.combine(chans, p.enabled))

    if conf.loop.fast_path:  # the same loop, compiled (rtc/fast/dmcomb.py)
        from rtc.fast import dmcomb as fast

        fast.run(rt, reader, chans, out, comb)
    else:
        rt.running_now()
    while rt.alive:
        res = reader.wait(0.2)
        if res.status != streams.OK:
            if res.status == streams.RECREATED:  # a channel writer re-created its stream
                rt.input_gap(reader, res)
                loop_cnt = chans[LOOP_CHANNEL].cnt
            rt.status.heartbeat()
            continue
        t0 = time.monotonic_ns()
        if rt.params.version != version:
            version = rt.params.version
            p = rt.params.values()
        total = comb.combine(chans, p.enabled)
        src = chans[LOOP_CHANNEL]
        loop_written = any(s is src for s in res.stream)
        missed = 0
        if loop_written:
            missed = max(0, src.cnt - loop_cnt - 1)  # loop frames this sum never saw
            loop_cnt = src.cnt
            out.write(total, source_cnt=src.source_cnt, source_time_ns=src.source_time_ns)
            lat[nlat % lat.size] = (time.monotonic_ns() - src.source_time_ns) * 1e-3
            nlat += 1
            if nlat % 100 == 0:
                window = lat[: min(nlat, lat.size)]
                rt.status.set_extra("latency_us", lat[(nlat - 1) % lat.size])
                rt.status.set_extra("latency_us_median", float(np.median(window)))
                rt.status.set_extra("latency_us_p99", float(np.percentile(window, 99)))
        else:
            out.write(total)
        rt.status.tick(time.monotonic_ns() - t0, missed=missed)
        if comb.bad_channels or comb.clipped:
            rt.status.set_extra("bad_channels", comb.bad_channels)
            rt.status.set_extra("clipped", comb.clipped)
    reader.close()
    out.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "dmcomb"))
