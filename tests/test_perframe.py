"""Each RT process's per-frame function, in process, against a plain-numpy reference written here.

The processes run these very functions inside their compiled loops (processes/NAME.py); the
loops themselves (waits, stamps, gaps) are tested with real processes in tests/test_chain.py.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from processes import ctrl, dmcomb, mvm, wfsproc
from rtc.config import PROJECT_ROOT as REPO
from rtc.control import integrator as ig
from rtc.fast import core
from rtc.fast.prims import FW
from rtc.frame.wfs import Photometry

N, A, M = 12, 50, 19


# ---------------------------------------------------------------------------------- references
def ref_signal(masks, frame, dark, ref):
    flux = np.tensordot(masks.astype(np.float64), frame.astype(np.float64) - dark, axes=2)
    return flux / flux.sum() - ref, flux.sum()


def ref_ctrl(cmd, modeval, gain, leak, mode_gain, mode_leak, dmmodes, stroke):
    cmd = leak * mode_leak * cmd - gain * mode_gain * modeval.astype(np.float64)
    return cmd, np.clip(np.tensordot(cmd, dmmodes.astype(np.float64), axes=1), -stroke, stroke)


def ref_dm_sum(chans, enabled, stroke):
    use = [c for c in range(chans.shape[0]) if enabled >> c & 1 and np.isfinite(chans[c]).all()]
    return np.clip(chans[use].astype(np.float64).sum(axis=0), -stroke, stroke)


# ---------------------------------------------------------------------------------- wfsproc
def _masks(n=M, shape=(40, 40), seed=3):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    c = rng.uniform(4, shape[0] - 4, size=(n, 2))
    return np.array([np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 1.28) for cy, cx in c])


@pytest.mark.parametrize("use_dark,use_ref", [(1, 1), (0, 1), (1, 0)])
def test_wfs_step_is_dark_subtracted_normalised_photometry_minus_the_reference(use_dark, use_ref):
    masks = _masks()
    rng = np.random.default_rng(1)
    frame = rng.uniform(0, 500, (40, 40)).astype(np.uint16)
    w = wfsproc.work(Photometry(masks, threshold=0.0).spots, 1600, M)
    w.dark[:] = 20.0
    w.ref[:] = rng.uniform(0, 0.1, M)
    w.pv[wfsproc.P.use_dark], w.pv[wfsproc.P.use_ref] = use_dark, use_ref
    total = wfsproc.wfs_step(w, frame.reshape(-1))
    expect, flux = ref_signal(masks, frame, w.dark.reshape(40, 40) * use_dark, w.ref * use_ref)
    assert total == pytest.approx(flux, rel=1e-6)
    np.testing.assert_allclose(w.sig, expect, rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------------------------- mvm
def test_matvec_is_the_matrix_vector_product():
    rng = np.random.default_rng(2)
    w = mvm.work(N, M)
    w.cmat[:] = rng.normal(0, 1, (N, M))
    sig = rng.normal(0, 0.1, M).astype(np.float32)
    mvm.matvec(w.cmat, sig, w.modeval)
    np.testing.assert_allclose(w.modeval, w.cmat.astype(np.float64) @ sig, rtol=1e-6, atol=1e-7)
    assert core.rms(w.modeval) == pytest.approx(np.sqrt(np.mean(w.modeval.astype(np.float64) ** 2)))


# ---------------------------------------------------------------------------------- ctrl
def _ctrl_work(seed=3, stroke=0.3):
    rng = np.random.default_rng(seed)
    w = ctrl.work(N, (A, A), np.zeros(512, np.int64))
    w.dmmodes[:] = rng.normal(0, 0.05, (N, A, A))
    w.mode_gain[:] = rng.uniform(0.5, 1.5, N)
    w.mode_leak[:] = rng.uniform(0.98, 1.0, N)
    w.cmd[:] = rng.normal(0, 0.2, N)
    pv = {"loop": 1.0, "gain": 0.2, "leak": 0.99, "stroke_um": stroke, "divergence_rad": 3.0, "dm_stall_frames": 10}
    for k, v in pv.items():
        w.pv[getattr(ctrl.P, k)] = v
    return w, rng


def test_ctrl_step_closed_is_the_leaky_integrator_clipped_to_the_stroke():
    w, rng = _ctrl_work(stroke=0.1)
    modeval = rng.normal(0, 0.1, N).astype(np.float32)
    cmd0 = w.cmd.copy()
    expect_cmd, expect_map = ref_ctrl(cmd0, modeval, 0.2, 0.99, w.mode_gain, w.mode_leak, w.dmmodes[0], 0.1)
    assert np.abs(np.tensordot(expect_cmd, w.dmmodes[0], axes=1)).max() > 0.1  # the clip is exercised
    code = ctrl.ctrl_step(w, w.dmmodes[0], modeval, 0)
    assert ig.STATUS[code] == "clipped"
    np.testing.assert_allclose(w.cmd, expect_cmd, rtol=1e-12)
    np.testing.assert_allclose(w.dmmap, expect_map, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("loop,held", [(0.0, 0), (1.0, 1)])
def test_ctrl_step_open_or_held_holds_the_command(loop, held):
    w, rng = _ctrl_work(stroke=10.0)
    w.pv[ctrl.P.loop] = loop
    cmd0 = w.cmd.copy()
    assert ig.STATUS[ctrl.ctrl_step(w, w.dmmodes[0], rng.normal(0, 0.1, N).astype(np.float32), held)] == "ok"
    np.testing.assert_array_equal(w.cmd, cmd0)
    np.testing.assert_allclose(w.dmmap, np.tensordot(cmd0, w.dmmodes[0].astype(np.float64), axes=1), rtol=1e-5,
                               atol=1e-6)


def test_a_non_finite_measurement_opens_the_loop_and_keeps_the_command():
    w, rng = _ctrl_work(stroke=10.0)
    modeval = rng.normal(0, 0.1, N).astype(np.float32)
    modeval[4] = np.nan
    cmd0 = w.cmd.copy()
    assert ig.STATUS[ctrl.ctrl_step(w, w.dmmodes[0], modeval, 0)] == "nonfinite"
    assert w.pv[ctrl.P.loop] == 0.0
    np.testing.assert_array_equal(w.cmd, cmd0)
    assert np.isfinite(w.dmmap).all()


def test_a_diverging_command_opens_the_loop_and_flattens_the_dm():
    w, rng = _ctrl_work(stroke=10.0)
    assert ig.STATUS[ctrl.ctrl_step(w, w.dmmodes[0], np.full(N, 100.0, np.float32), 0)] == "diverged"
    assert w.pv[ctrl.P.loop] == 0.0 and not w.cmd.any() and not w.dmmap.any()


def test_the_dm_counts_as_stalled_after_dm_stall_frames_without_a_new_map():
    w, _ = _ctrl_work()
    ctl = core.new_ctl(0.2, 0)
    seen = []
    for k in range(15):
        if k == 12:
            w.dmo[FW] += 1  # the DM moves again
        seen.append(ctrl.dm_still(ctl, w))
    assert seen == [0] * 9 + [1, 1, 1] + [0, 0, 0]  # held on the 10th frame without a new map


def test_ctrl_switches_control_modes_on_the_first_frame_of_their_generation():
    ctl = core.new_ctl(0.2, 0)
    ctl[ctrl.C_GEN_USED], ctl[ctrl.C_GEN_NEXT], ctl[ctrl.C_ACTIVE] = 3, -1, 0
    assert ctrl.modes_for(ctl, 3) == 0 and ctl[ctrl.C_ACTIVE] == 0      # a frame of the modes in use
    assert ctrl.modes_for(ctl, 4) == 1 and ctrl.modes_for(ctl, 4) == 0  # not taken: asked for once
    ctl[ctrl.C_GEN_NEXT] = 4                                            # taken into the other buffer
    assert ctrl.modes_for(ctl, 3) == 0 and ctl[ctrl.C_ACTIVE] == 0      # mvm still on the old matrix
    assert ctrl.modes_for(ctl, 4) == 0                                  # its first frame switches
    assert (ctl[ctrl.C_ACTIVE], ctl[ctrl.C_GEN_USED], ctl[ctrl.C_GEN_NEXT]) == (1, 4, -1)
    ctl[ctrl.C_GEN_NEXT] = 6                                            # two loads: ctrl has the newest
    assert ctrl.modes_for(ctl, 5) == 0 and ctl[ctrl.C_ACTIVE] == 1      # an older one: the modes stay
    assert ctrl.modes_for(ctl, 6) == 0 and (ctl[ctrl.C_ACTIVE], ctl[ctrl.C_GEN_USED]) == (0, 6)


# ---------------------------------------------------------------------------------- dmcomb
def test_dmcomb_sums_what_moved_and_stamps_the_loop_channels_source():
    from rtc.fast.bind import IsioIn, IsioOut, stand_in_in, stand_in_isio
    from rtc.fast.prims import write_frame
    npix = 16
    ins = [stand_in_in((npix,), np.float32) for _ in range(8)]
    no_isio = tuple(IsioIn(stand_in_isio((npix,), np.float32), np.zeros(npix, np.float32)) for _ in ins)
    ch = dmcomb.Chans(tuple(i.hdr for i in ins), tuple(i.pay for i in ins), no_isio,
                      IsioOut(stand_in_isio((npix,), np.float32)))
    w = dmcomb.work(8, npix, 1.0)
    ts, none = np.zeros(2, np.int64), np.zeros(1, np.int64)
    rng = np.random.default_rng(9)
    chans = rng.normal(0, 0.4, (8, npix)).astype(np.float32)
    chans[5, 3] = np.inf
    for c in range(8):  # the loop channel (1) carries camera frame 400; the others their own counts
        write_frame(ins[c].hdr, ins[c].pay, chans[c], 400 if c == 1 else -1, 123 if c == 1 else -1, none, 0, ts)
    stamp = np.zeros(5, np.int64)
    assert dmcomb.take_channels(ch, w, stamp) == core.R_FRAME
    assert tuple(w.src) == (400, 123) and list(w.have) == [1] * 8
    bad, clipped = dmcomb.sum_channels(w.buf, w.kinds, 255, 1.0, w.out)
    assert bad == 1 << 5
    np.testing.assert_allclose(w.out, ref_dm_sum(chans, 255, 1.0), rtol=1e-6, atol=1e-7)
    write_frame(ins[3].hdr, ins[3].pay, np.zeros(npix, np.float32), -1, -1, none, 0, ts)  # the disturbance moves
    assert dmcomb.take_channels(ch, w, stamp) == core.R_FRAME
    assert tuple(w.src) == (400, 123) and w.kinds[3] == 0  # the source is still the loop's newest frame


# ---------------------------------------------------------------------------------- interpreted
def test_a_per_frame_function_runs_interpreted_with_numba_disabled():
    """NUMBA_DISABLE_JIT=1 runs the very same code as plain Python (for a debugger)."""
    code = ("import numpy as np, numba\n"
            "from processes import mvm\n"
            "from rtc.fast import core\n"
            "assert not hasattr(mvm.matvec, 'py_func'), 'numba compiled it'\n"
            "w = mvm.work(3, 4); w.cmat[:] = np.arange(12).reshape(3, 4)\n"
            "mvm.matvec(w.cmat, np.ones(4, np.float32), w.modeval)\n"
            "print(w.modeval.tolist(), core.rms(np.array([3.0, 4.0])))\n")
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[6.0,", "22.0,", "38.0]", str(np.sqrt(12.5))]
