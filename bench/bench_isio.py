"""ImageStreamIO: the project's native implementation against libImageStreamIO, same streams, same run.

    python -m bench.bench_isio [--frames N] [--loop S] [--json FILE]

Write + post (in this process, a 40x40 uint16 stream with 10 semaphores, each taken between two
frames as readers would, so that every write posts all 10):
  native-njit   streams.isio_fast.write called from a compiled loop (what the RT loops do)
  lib-njit      libImageStreamIO from a compiled loop: write flag, memcpy, ImageStreamIO_UpdateIm
  lib-ctypes    the same from Python through ctypes
  native-py     streams.isio.IsioStream.write from Python
Wait + read (a camera in C, bench/isio_peer.c on the real library, writes 40x40 uint16 at 1 kHz;
latency = time after the untorn copy - the frame's writetime; a frame whose writetime is unknown, 0 or
before the stream's creation, is timed from the reader's clock at the take, as wfsproc does, and counted
in the column "untimed"):
  native-njit   isio_fast.wait_new + isio_fast.read in a compiled loop
  lib-njit      ImageStreamIO_semwait + cnt0/write-flag checked memcpy in a compiled loop
  lib-ctypes    ImageStreamIO_semtimedwait through ctypes + memmove, from Python
Prints median, p99, max (us), frames missed, untimed frames, and each variant's ratio to native-njit. With
``--loop S``, the loop itself on native edges and on ImageStreamIO edges (conf/cacao.yaml), S s each.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
from numba import types

from bench.isio_build import build
from rtc.fast.prims import clock_gettime, fence, now_ns
from streams import isio
from streams import isio_fast as F
from streams import isio_layout as IL

_IMAGE_BYTES = 1024  # >= sizeof(IMAGE) (248 on x86-64)
_IMG_MD, _IMG_ARRAY = 120, 128  # offsetof(IMAGE, md), offsetof(IMAGE, array)
_UpdateIm = types.ExternalFunction("ImageStreamIO_UpdateIm", types.int64(types.intp))
_semtimedwait = types.ExternalFunction("ImageStreamIO_semtimedwait",
                                      types.int32(types.intp, types.int32, types.intp))
_memcpy = types.ExternalFunction("memcpy", types.intp(types.intp, types.intp, types.intp))
_sem_trywait = types.ExternalFunction("sem_trywait", types.int32(types.intp))


def stats(lat_ns: np.ndarray, missed: int = 0, untimed: int = 0) -> dict:
    """untimed: frames whose latency is from the reader's clock at the take (writetime unknown)."""
    us = np.asarray(lat_ns, np.float64) / 1e3
    return {"n": int(us.size), "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "missed": int(missed), "untimed": int(untimed)}


@numba.njit(nogil=True, cache=True)
def _take_posts(sems):
    """What readers would do between two frames: take the posts (else the writers skip posting at MAXVAL)."""
    for i in range(sems.shape[0]):
        _sem_trywait(sems[i])


@numba.njit(nogil=True, cache=True)
def _native_writes(v, src, out, ts):
    for k in range(out.shape[0]):
        t0 = now_ns(ts)
        F.write(v, src, -1, -1, ts)
        out[k] = now_ns(ts) - t0
        _take_posts(v.sems)


@numba.njit(nogil=True)
def _lib_writes(image, md, raw, src, nbytes, sems, out, ts):
    for k in range(out.shape[0]):
        t0 = now_ns(ts)
        md[IL.MD_WRITE] = 1
        fence()
        _memcpy(raw, src.ctypes.data, nbytes)
        fence()
        _UpdateIm(image)
        out[k] = now_ns(ts) - t0
        _take_posts(sems)


@numba.njit(nogil=True, cache=True)
def _native_reads(v, semindex, last, total, dst, lat, ts):
    stamp = np.zeros(4, np.int64)
    missed = 0
    for k in range(lat.shape[0]):
        if F.wait_new(v, semindex, last, 2_000_000_000, ts) != F.POSTED:
            return k, missed
        F.read(v, dst, stamp, ts)
        lat[k] = now_ns(ts) - stamp[1]
        missed += stamp[0] - last - 1
        last = stamp[0]
        if last >= total:
            return k + 1, missed
    return lat.shape[0], missed


@numba.njit(nogil=True)
def _lib_reads(image, semindex, last, total, w, md, raw, dst, nbytes, lat, ts):
    missed = untimed = 0
    created = w[F._W_CREATED] * 1_000_000_000 + w[F._W_CREATED + 1]
    dl = np.zeros(2, np.int64)
    for k in range(lat.shape[0]):
        while True:
            clock_gettime(0, dl.ctypes.data)  # CLOCK_REALTIME, sem_timedwait's clock
            dl[0] += 2
            if _semtimedwait(image, semindex, dl.ctypes.data) != 0:
                return k, missed, untimed
            if w[IL.W_CNT0] > last:
                break
        take = F.now_tai(ts)
        while True:
            c = w[IL.W_CNT0]
            if md[IL.MD_WRITE] != 0:
                continue
            fence()
            _memcpy(dst.ctypes.data, raw, nbytes)
            wt = w[IL.W_WRITETIME] * 1_000_000_000 + w[IL.W_WRITETIME + 1]
            fence()
            if md[IL.MD_WRITE] == 0 and w[IL.W_CNT0] == c:
                break
        if wt <= created:  # unknown: from the take
            wt = take
            untimed += 1
        lat[k] = F.now_tai(ts) - wt
        missed += c - last - 1
        last = c
        if last >= total:
            return k + 1, missed, untimed
    return lat.shape[0], missed, untimed


class Lib:
    """libImageStreamIO loaded twice: for ctypes, and into numba's symbol table."""

    def __init__(self, path: Path):
        import llvmlite.binding as llvm
        llvm.load_library_permanently(str(path))
        self.c = ctypes.CDLL(str(path))
        self.c.ImageStreamIO_openIm.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        self.c.ImageStreamIO_closeIm.argtypes = [ctypes.c_void_p]
        self.c.ImageStreamIO_UpdateIm.argtypes = [ctypes.c_void_p]
        self.c.ImageStreamIO_getsemwaitindex.argtypes = [ctypes.c_void_p, ctypes.c_int]
        self.c.ImageStreamIO_semtimedwait.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]

    def open(self, name: str):
        buf = ctypes.create_string_buffer(_IMAGE_BYTES)
        if self.c.ImageStreamIO_openIm(buf, name.encode()) != 0:
            raise RuntimeError(f"ImageStreamIO_openIm({name}) failed")
        md = ctypes.c_void_p.from_buffer(buf, _IMG_MD).value
        raw = ctypes.c_void_p.from_buffer(buf, _IMG_ARRAY).value
        return buf, md, raw


def bench_writes(lib: Lib, frames: int) -> dict:
    s = isio.create("bench_isio_w", (40, 40), "uint16")
    src = (np.arange(1600) % 4096).astype(np.uint16)
    ts = np.zeros(2, np.int64)
    out = np.zeros(frames, np.int64)
    res = {}
    _native_writes(s.view, src, out[:10], ts)
    _native_writes(s.view, src, out, ts)
    res["native-njit"] = stats(out)
    buf, md, raw = lib.open("bench_isio_w")
    mdv = np.ctypeslib.as_array(ctypes.cast(md, ctypes.POINTER(ctypes.c_uint8)), (IL.MD_BYTES,))
    img = ctypes.addressof(buf)
    _lib_writes(img, mdv, raw, src, src.nbytes, s.view.sems, out[:10], ts)
    _lib_writes(img, mdv, raw, src, src.nbytes, s.view.sems, out, ts)
    res["lib-njit"] = stats(out)
    upd, mv = lib.c.ImageStreamIO_UpdateIm, ctypes.memmove
    sp = src.ctypes.data
    for k in range(frames):
        t0 = time.monotonic_ns()
        mdv[IL.MD_WRITE] = 1
        mv(raw, sp, 3200)
        upd(buf)
        out[k] = time.monotonic_ns() - t0
        _take_posts(s.view.sems)
    res["lib-ctypes"] = stats(out)
    for k in range(frames):
        t0 = time.monotonic_ns()
        s.write(src)
        out[k] = time.monotonic_ns() - t0
        _take_posts(s.view.sems)
    res["native-py"] = stats(out)
    lib.c.ImageStreamIO_closeIm(buf)
    s.close()
    isio.remove("bench_isio_w")
    return res


def bench_reads(lib: Lib, peer: str, frames: int) -> dict:
    res = {}
    for variant in ("native-njit", "lib-njit", "lib-ctypes"):
        name = f"bench_isio_r{os.getpid()}"
        cam = subprocess.Popen([peer, "camera", name, "u16", "40", "40", str(frames), "1000", "1"],
                               stdout=subprocess.PIPE, text=True)
        try:
            cam.stdout.readline()
            lat = np.zeros(frames, np.int64)
            ts = np.zeros(2, np.int64)
            dst = np.zeros(1600, np.uint16)
            if variant == "native-njit":
                s = isio.open(name)
                _native_reads(s.view, 0, 0, frames, dst, lat[:0], ts)  # compiled before the camera starts
                with s.reader() as rd:
                    k, missed = _native_reads(s.view, rd.semindex, rd.last, frames, dst, lat, ts)
                untimed = s.untimed_reads  # isio_fast.read stamps those at the take
                s.close()
            else:
                buf, md, raw = lib.open(name)
                mdv = np.ctypeslib.as_array(ctypes.cast(md, ctypes.POINTER(ctypes.c_uint8)), (IL.MD_BYTES,))
                w = np.ctypeslib.as_array(ctypes.cast(md, ctypes.POINTER(ctypes.c_int64)), (IL.MD_BYTES // 8,))
                img = ctypes.addressof(buf)
                if variant == "lib-njit":
                    _lib_reads(img, 0, 0, frames, w, mdv, raw, dst, 3200, lat[:0], ts)  # compiled first
                last = int(w[IL.W_CNT0])
                idx = lib.c.ImageStreamIO_getsemwaitindex(buf, 0)  # the camera starts now
                if variant == "lib-njit":
                    k, missed, untimed = _lib_reads(img, idx, last, frames, w, mdv, raw, dst, 3200, lat, ts)
                else:
                    k, missed, untimed = _ctypes_reads(lib, buf, idx, last, frames, w, mdv, raw, dst, lat)
                lib.c.ImageStreamIO_closeIm(buf)
            res[variant] = stats(lat[:k], missed, untimed)
        finally:
            cam.kill()
            cam.wait()
            isio.remove(name, missing_ok=True)
    return res


def _ctypes_reads(lib, buf, idx, last, total, w, mdv, raw, dst, lat):
    class Timespec(ctypes.Structure):
        _fields_ = [("s", ctypes.c_int64), ("ns", ctypes.c_int64)]
    wait, mv = lib.c.ImageStreamIO_semtimedwait, ctypes.memmove
    dp = dst.ctypes.data
    missed = untimed = 0
    created = int(w[F._W_CREATED] * 10**9 + w[F._W_CREATED + 1])
    for k in range(lat.shape[0]):
        while True:
            dl = time.clock_gettime_ns(time.CLOCK_REALTIME) + 2_000_000_000
            if wait(buf, idx, ctypes.byref(Timespec(dl // 10**9, dl % 10**9))) != 0:
                return k, missed, untimed
            if w[IL.W_CNT0] > last:
                break
        take = time.clock_gettime_ns(IL.CLOCK_TAI)
        while True:
            c = int(w[IL.W_CNT0])
            if mdv[IL.MD_WRITE]:
                continue
            mv(dp, raw, 3200)
            wt = int(w[IL.W_WRITETIME] * 10**9 + w[IL.W_WRITETIME + 1])
            if not mdv[IL.MD_WRITE] and w[IL.W_CNT0] == c:
                break
        if wt <= created:  # unknown: from the take
            wt, untimed = take, untimed + 1
        lat[k] = time.clock_gettime_ns(IL.CLOCK_TAI) - wt
        missed += c - last - 1
        last = c
        if last >= total:
            return k + 1, missed, untimed
    return lat.shape[0], missed, untimed


def _private_conf(src: Path, tmp: Path, name: str, port: int):
    """A copy of conf ``src`` with its own loop name, DM index, run folder and zenoh port."""
    import yaml

    from rtc import config
    data = config.raw(src)
    used = {f[2:4] for f in os.listdir("/dev/shm") if f.startswith("dm") and f[2:4].isdigit()}
    data["loop"].update(name=name, dm_index=next(i for i in range(60, 100) if f"{i:02d}" not in used),
                        run_dir=str(tmp / name), calib_dir=str(tmp / name / "calib"),
                        cache_dir=str(config.PROJECT_ROOT / "cache"))
    data["zenoh"]["listen"] = f"tcp/127.0.0.1:{port}"
    data["optics"]["detector"]["dtype"] = "float32"  # the same camera on both edges (and one model cache)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return config.load(path)


def bench_loops(seconds: float) -> dict:
    """The loop on conf/plwfs.yaml's edges and on conf/cacao.yaml's (ImageStreamIO), one after the other:
    dmcomb's camera-frame -> DM latency (median, p99 over its last 1000 loop frames) and missed frames."""
    from rtc import config
    from rtc.params import StatusBlock
    from rtc.runtime import runctl
    res = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_isio_loop_"))
    for label, src in (("native", "plwfs.yaml"), ("isio", "cacao.yaml")):
        conf = _private_conf(config.PROJECT_ROOT / "conf" / src, tmp, f"bi{label[:3]}{os.getpid() % 1000}",
                             21000 + os.getpid() % 1000 + len(res))
        procs = tuple(p for p in runctl.loop_procs(conf) if p != "gateway")
        try:
            runctl.start(conf, procs, timeout=600)
            time.sleep(2.0)
            s0 = {p: StatusBlock.open(conf.loop.name, p).snapshot() for p in procs}
            time.sleep(seconds)
            s1 = {p: StatusBlock.open(conf.loop.name, p).snapshot() for p in procs}
        finally:
            runctl.stop(conf, quiet=True)
        d = s1["dmcomb"]
        res[label] = {"e2e_median_us": d["extra"]["latency_us_median"], "e2e_p99_us": d["extra"]["latency_us_p99"],
                      "frames": s1["wfsproc"]["loop_count"] - s0["wfsproc"]["loop_count"],
                      "missed": {p: s1[p]["missed_frames"] - s0[p]["missed_frames"] for p in procs}}
    shutil.rmtree(tmp, ignore_errors=True)
    return res


def _table(title: str, res: dict, untimed: bool = False) -> None:
    """One line a variant; with ``untimed``, the frames timed from the reader's take (writetime unknown)."""
    base = res["native-njit"]["median_us"]
    print(f"\n{title}")
    print(f"  {'variant':12s} {'n':>6s} {'median us':>10s} {'p99 us':>9s} {'max us':>9s} {'missed':>7s} "
          + (f"{'untimed':>8s} " if untimed else "") + f"{'x native':>9s}")
    for k, r in res.items():
        print(f"  {k:12s} {r['n']:6d} {r['median_us']:10.2f} {r['p99_us']:9.2f} {r['max_us']:9.1f} "
              f"{r['missed']:7d} " + (f"{r['untimed']:8d} " if untimed else "") + f"{r['median_us'] / base:9.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=3000, help="frames per variant (default 3000)")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--loop", type=float, default=0.0, metavar="S",
                    help="also run the loop S s on conf/plwfs.yaml's edges and on conf/cacao.yaml's, one after "
                         "the other, and compare their end-to-end latency and missed frames")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_isio_"))
    shm = Path(tempfile.mkdtemp(prefix="bench_isio_", dir="/dev/shm"))
    os.environ["MILK_SHM_DIR"] = str(shm)
    try:
        built = build(tmp)
        lib = Lib(built.lib)
        res = {"writes": bench_writes(lib, args.frames), "reads": bench_reads(lib, built.peer, args.frames)}
        if args.loop > 0:
            res["loop"] = bench_loops(args.loop)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(shm, ignore_errors=True)
    print(f"ImageStreamIO native vs libImageStreamIO, 40x40 uint16, {os.cpu_count()} cpus, load "
          f"{os.getloadavg()[0]:.2f}")
    _table("write + post 10 semaphores (in process)", res["writes"])
    _table("wait + read, camera in C on libImageStreamIO at 1 kHz (latency from its writetime; "
           "untimed: from the reader's take)", res["reads"], untimed=True)
    if "loop" in res:
        nat = res["loop"]["native"]["e2e_median_us"]
        print(f"\nthe loop, {args.loop:.0f} s at 1 kHz each (camera frame -> DM write, dmcomb's last 1000 loop frames)")
        print(f"  {'edges':8s} {'median us':>10s} {'p99 us':>9s} {'x native':>9s} {'frames':>7s}  missed per process")
        for k, r in res["loop"].items():
            print(f"  {k:8s} {r['e2e_median_us']:10.1f} {r['e2e_p99_us']:9.1f} {r['e2e_median_us'] / nat:9.2f} "
                  f"{r['frames']:7d}  {r['missed']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
