"""mvm: the reconstructor, ``modeval = cmat @ wfssig``, or the nonlinear model-based solve.

Per frame (compiled, `mvm_loop`): wait for ``{loop}_wfssig``, reconstruct the modal residual
with the control matrix (or the nonlinear solve), write ``{loop}_modeval`` with the camera frame's
source stamp, tagged with the calibration generation of the matrix that made it. A new control
matrix is taken between two frames (never while a frame is being reconstructed), when the loop's
calibration generation moves (``{loop}_calgen``, `rtc.calib.products.Follower`); a matrix that is
not finite is refused and the old one kept, with its generation.
Parameter ``reconstructor`` switches live between the linear one (0) and the nonlinear one (1):
damped Gauss-Newton on the optical model's forward kernel (`rtc.optics.nonlinear`), built at
start from the model cache and the conf's control basis; a switch takes effect on the next frame
and starts from the linear estimate (`rtc.optics.nonlinear.reconstruct`).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rtc.calib.products import Follower
from rtc.config import controlled_modes, wfs_signals
from rtc.fast import core
from rtc.fast.bind import slots, stand_in_drv, stand_in_in, stand_in_out
from rtc.fast.core import R_CALIB, R_DRY, R_FRAME
from rtc.fast.driver import Runner
from rtc.optics.nonlinear import LINEAR, GNModel, GNState, matvec, reconstruct, stand_in_gn  # noqa: F401 (matvec: mvm's)
from rtc.params import Param
from rtc.runtime.proc import RTProcess, run_main, stream_name

PARAMS = (
    Param("nmodes", 5, min=1, max=2500, readonly=True, doc="reconstructed modes (rows of cmat)"),
    Param("cmat_updates", 0, min=0, max=2**53, readonly=True, doc="control matrices taken so far"),
    Param("reconstructor", 0, min=0, max=1,
          doc="0: linear (cmat @ wfssig); 1: nonlinear (Gauss-Newton on the model, rtc.optics.nonlinear)"),
)
EXTRAS = ("residual_rms",)
X = slots(EXTRAS)


class Work(NamedTuple):
    """mvm's per-frame buffers."""

    cmat: np.ndarray     # float32 (nmodes, nsig): the matrix in use
    modeval: np.ndarray  # float32 (nmodes,): the frame's result
    gen: np.ndarray      # int64 (1,): the calibration generation of ``cmat`` (each frame's tag)
    kind: np.ndarray     # int64 (1,): the reconstructor (parameter ``reconstructor``)
    gm: GNModel          # the nonlinear reconstructor's reduced model (a stand-in when not built)
    st: GNState          # and its state


@numba.njit(nogil=True, cache=True)
def mvm_loop(drv, inp, outs, cals, w):
    """Frames until Python must act; returns a `rtc.fast.core` code."""
    if drv.ctl[core.C_DRY] != 0:
        return R_DRY
    while True:
        r = core.begin(drv, inp, outs, cals)
        if r != R_FRAME:
            return r
        reconstruct(w.kind[0], w.cmat, w.gm, w.st, inp.buf, w.modeval)
        core.post(drv, outs[0], w.modeval, w.gen[0])
        drv.ex[X.residual_rms] = core.rms(w.modeval)
        r = core.finish(drv)
        if r != R_FRAME:
            return r


def work(nmodes: int, nsig: int, gn: tuple | None = None) -> Work:
    """mvm's work bundle (the process and the warm-up build it here); ``gn`` = (GNModel, GNState) or a stand-in."""
    gm, st = gn if gn is not None else stand_in_gn(nmodes, nsig)
    z = np.zeros
    return Work(z((nmodes, nsig), np.float32), z(nmodes, np.float32), z(1, np.int64), z(1, np.int64), gm, st)


def nonlinear_refused(conf) -> str | None:
    """Why ``conf`` cannot run the nonlinear reconstructor (mvm parameter ``reconstructor`` = 1), or None."""
    if conf.optics.camera != "mono":
        return (f"optics.camera is {conf.optics.camera!r}: the nonlinear reconstructor models the monochromatic "
                f"lantern at optics.wavelength_um and one DM state per frame, not this camera's sub-bands and "
                f"exposure; use the linear reconstructor (mvm reconstructor = 0) or optics.camera: mono")
    if conf.control.svd_modes:
        return "control.svd_modes is set (the nonlinear reconstructor solves for the basis modes)"
    if wfs_signals(conf) != conf.optics.lantern.ports:
        return "the camera is dispersed (the nonlinear reconstructor models the undispersed ports)"
    return None


def nonlinear_for(conf, log=None) -> tuple | None:
    """The nonlinear reconstructor of ``conf`` (model cache, control basis), or None with the reason logged."""
    why = nonlinear_refused(conf)
    if why is None:
        from rtc import optics
        from rtc.optics.nonlinear import build_gn

        try:
            model = optics.load_model(conf)
        except optics.ModelCacheError as exc:
            why = str(exc)
        else:
            return build_gn(model, optics.modes.basis(model, conf.control.basis, conf.control.nmodes))
    if log is not None:
        log.warning("nonlinear reconstructor unavailable: %s", why)
    return None


_preloaded: dict[str, tuple | None] = {}  # a hot standby's nonlinear reconstructor, built before it waits


def preload(conf, log) -> None:
    """Build the nonlinear reconstructor before a hot standby waits (`rtc.runtime.standby`): ~0.2 s."""
    _preloaded[str(conf.path)] = nonlinear_for(conf, log)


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
    out = rt.create_output(stream_name(conf, "modeval"), (n,), np.float32)
    run = Runner(rt, wfssig, [out])
    gn = _preloaded.pop(str(conf.path)) if str(conf.path) in _preloaded else nonlinear_for(conf, rt.log)
    w = work(n, m, gn)
    incoming = np.zeros_like(w.cmat)
    counts = {"updates": 0}
    cal = Follower(conf, ("cmat",))
    run.watch(cal.calgen)

    def take_cmat():  # between frames: take the new generation's matrix whole, or not at all
        g = run.take_generation(cal, {"cmat": incoming})
        if g is None:
            return
        if "cmat" not in cal.changed:
            w.gen[0] = g.gen  # the same matrix, now in force as this generation's
        elif np.isfinite(incoming).all():
            w.cmat[...] = incoming
            w.gen[0] = g.gen
            counts["updates"] += 1
            rt.params.set_internal("cmat_updates", counts["updates"])
            rt.log.info("calibration generation %d: took the control matrix", g.gen)
        else:  # load_into_loop refuses such a matrix: this guards against a stream written by hand
            rt.log.error("refused the control matrix of generation %d: it holds non-finite values; keeping the old one",
                         g.gen)

    def params():
        run.ctl[core.C_PVER] = rt.params.version
        kind = int(rt.params.values().reconstructor)
        if kind != LINEAR and gn is None:
            rt.log.error("reconstructor = %d refused: the nonlinear reconstructor is unavailable (%s); staying "
                         "linear", kind, nonlinear_refused(conf) or "see the start log")
            rt.params.set_internal("reconstructor", LINEAR)
            kind = LINEAR
        w.kind[0] = kind

    def args():
        return run.drv, run.inp, run.outs, run.cals, w

    params()
    take_cmat()
    run.compile(mvm_loop, args())
    rt.running_now()
    run.serve("mvm", mvm_loop, args, {core.R_PARAMS: params, R_CALIB: take_cmat})
    out.close()
    cal.close()
    rt.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main, "mvm"))
