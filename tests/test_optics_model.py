"""Physics of the optical model, checked against explicit hcipy propagation and its own equations."""

from __future__ import annotations

import hcipy
import numpy as np
import pytest

from rtc import config, optics
from rtc.optics.response import linear_range

CONF = config.load()
LAM = CONF.optics.wavelength_um * 1e-6
D = CONF.optics.pupil_diameter_m
FNUM = CONF.optics.lantern.f_number


@pytest.fixture(scope="module")
def explicit():
    """An independent hcipy bench: aperture, DeformableMirror, Fraunhofer propagator, fiber."""
    m = CONF.optics
    grid = hcipy.make_pupil_grid(m.pupil_samples, D)
    aperture = hcipy.evaluate_supersampled(hcipy.make_scexao_aperture(with_masks=False), grid, 4)
    pitch = D / m.dm.actuators_across_pupil
    infl = hcipy.make_gaussian_influence_functions(grid, m.dm.actuators, pitch, crosstalk=m.dm.coupling)
    dm = hcipy.DeformableMirror(infl)
    v = 8.5355  # inside the 19-mode interval 8.417 < V < 8.654 (Bessel-function zeros)
    radius = v * LAM / (2 * np.pi * m.lantern.core_na)
    fgrid = hcipy.make_focal_grid(8, 10, spatial_resolution=LAM * FNUM)
    prop = hcipy.FraunhoferPropagator(grid, fgrid, focal_length=FNUM * D)
    fiber = hcipy.StepIndexFiber(radius, m.lantern.core_na, 1.0)
    return grid, aperture, dm, prop, fiber


def _explicit_ports(explicit, transfer, surface_um=None, phase=None):
    grid, aperture, dm, prop, fiber = explicit
    field = aperture / np.sqrt(np.sum(aperture) * grid.weights)  # unit power = open area (grey pixels)
    wf = hcipy.Wavefront(hcipy.Field(field.astype(complex), grid), LAM)
    if phase is not None:
        wf.electric_field *= np.exp(1j * phase)
    if surface_um is not None:
        dm.actuators = surface_um.ravel() * 1e-6  # hcipy: m of surface, phase = 2 k surface
        wf = dm.forward(wf)
    c_lp = fiber.modal_decomposition(prop.forward(wf))
    return transfer @ c_lp


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_cached_matrix_agrees_with_explicit_hcipy_propagation_on_random_dm_screens(optics_model, explicit, seed):
    rng = np.random.default_rng(seed)
    surface = 0.05 * rng.standard_normal(optics_model.dm_shape)  # um, ~0.4 rad RMS of phase
    ours = optics_model.amplitudes(surface)
    ref = _explicit_ports(explicit, optics_model.transfer, surface_um=surface)
    assert np.abs(ours - ref).max() < 1e-4 * np.abs(ref).max()


@pytest.mark.parametrize("seed", [4, 5])
def test_cached_matrix_agrees_with_explicit_hcipy_propagation_on_random_zernike_screens(optics_model, explicit, seed):
    grid = explicit[0]
    zb = hcipy.make_zernike_basis(30, D, grid, starting_mode=2)
    coeffs = np.random.default_rng(seed).standard_normal(30) * 0.3
    phase = np.asarray(zb.transformation_matrix @ coeffs)
    ours = optics_model.matrix @ np.exp(1j * phase[optics_model.pupil_index])
    ref = _explicit_ports(explicit, optics_model.transfer, phase=phase)
    # residual ~2e-4: the focal plane is cut at +-8 lambda/D in the model, +-10 in this check
    assert np.abs(ours - ref).max() < 5e-4 * np.abs(ref).max()


def test_dm_phase_matches_hcipy_deformable_mirror(optics_model, explicit):
    grid, _, dm, _, _ = explicit
    surface = np.random.default_rng(7).standard_normal(optics_model.dm_shape) * 0.1
    dm.actuators = surface.ravel() * 1e-6
    ref = 4 * np.pi * np.asarray(dm.surface) / LAM
    ours = optics_model.phase_from_surface(surface).ravel()
    assert np.abs(ours - ref).max() < 1e-5 * np.abs(ref).max()


@pytest.mark.parametrize("seed", [11, 12])
def test_unitary_lantern_conserves_the_coupled_power(optics_model, seed):
    rng = np.random.default_rng(seed)
    surface = 0.03 * rng.standard_normal(optics_model.dm_shape)
    field = np.exp(1j * optics_model.pupil_phase(surface))
    lp_power = np.sum(np.abs(optics_model.lp_matrix @ field) ** 2)
    assert np.sum(optics_model.ports(surface)) == pytest.approx(lp_power, rel=1e-10)
    assert 0 < lp_power <= optics_model.coupling_efficiency * (1 + 1e-12)  # aberrations only lose light


def test_flat_wavefront_coupling_efficiency_lies_in_0_1(optics_model):
    eta = optics_model.coupling_efficiency
    print(f"\nflat-wavefront coupling efficiency: {eta:.4f}")
    assert 0 < eta <= 1
    assert np.sum(optics_model.ports(np.zeros(optics_model.dm_shape))) == pytest.approx(eta, rel=1e-12)


def test_global_phase_piston_changes_no_port(optics_model):
    surface = 0.03 * np.random.default_rng(3).standard_normal(optics_model.dm_shape)
    phase = optics_model.pupil_phase(surface)
    p0 = np.abs(optics_model.matrix @ np.exp(1j * phase)) ** 2
    p1 = np.abs(optics_model.matrix @ np.exp(1j * (phase + 1.234))) ** 2
    np.testing.assert_allclose(p1, p0, rtol=1e-10, atol=1e-15)


def test_jacobian_matches_central_differences(optics_model):
    modes = optics.modes.zernike(optics_model, 6).astype(np.float64)
    jac = optics_model.jacobian(modes)
    eps = 1e-4
    for j, m in enumerate(modes):
        plus, minus = optics_model.ports(eps * m), optics_model.ports(-eps * m)
        fd = (plus / plus.sum() - minus / minus.sum()) / (2 * eps)
        np.testing.assert_allclose(jac[:, j], fd, atol=1e-6 * np.abs(jac).max())


@pytest.mark.parametrize("noll", [2, 3, 4, 5, 6])
def test_response_is_linear_in_small_aberrations(optics_model, noll):
    mode = optics.modes.zernike(optics_model, noll - 1)[noll - 2].astype(np.float64)
    jac = optics_model.jacobian(mode[None])[:, 0]
    p0 = optics_model.ports(np.zeros(optics_model.dm_shape))
    p0 = p0 / p0.sum()
    for a in (1e-3, 1e-2):  # quadratic error: relative deviation ~ a, so below 5 a
        p = optics_model.ports(a * mode)
        lin = jac * a
        assert np.linalg.norm(p / p.sum() - p0 - lin) < 5 * a * np.linalg.norm(lin)
    est = linear_range(optics_model, mode, kind="estimate")
    strict = linear_range(optics_model, mode, kind="response")
    print(f"\nNoll {noll}: linear to 10% up to {est:.2f} rad RMS (single-mode estimate), "
          f"{strict:.2f} rad RMS (every port)")
    assert est >= strict >= 0.04


def _sensed(jac, threshold):
    s = np.linalg.svd(jac, compute_uv=False)
    return s, int(np.sum(s > threshold * s[0]))


def test_response_to_the_first_20_zernikes_has_rank_at_most_18(optics_model):
    s, rank = _sensed(optics_model.jacobian(optics.modes.zernike(optics_model, 20)), 1e-8)
    _, strong = _sensed(optics_model.jacobian(optics.modes.zernike(optics_model, 20)), 0.1)
    print(f"\n20 Zernikes: numerical rank {rank}; {strong} singular values above 10% of the largest "
          f"(the bench found 12 control modes); s/s0 = {np.round(s / s[0], 3)}")
    assert rank <= 18  # 19 ports, minus 1 for the normalisation of the fluxes
    assert strong >= 5


def test_lwe_response_senses_11_degrees_of_freedom_and_not_the_global_piston(optics_model):
    jac = optics_model.jacobian(optics.modes.lwe(optics_model))
    s, rank = _sensed(jac, 1e-4)
    _, strong = _sensed(jac, 0.1)
    print(f"\nLWE: rank {rank} of 11 dof (s > 1e-4 s0); {strong} above 10% of the largest singular "
          f"value (the bench sensed 8); s/s0 = {np.round(s / s[0], 4)}")
    # The four segment pistons add up to a DM piston: a constant phase except for the 1% ripple of
    # the Gaussian influence functions, so its response per rad of mean phase is tiny.
    piston = np.ones(optics_model.dm_shape)
    per_rad = optics_model.jacobian(piston[None])[:, 0] / optics_model.pupil_phase(piston).mean()
    assert np.linalg.norm(per_rad) < 1e-4 * s[0]
    assert rank == 11


def test_psf_matches_hcipy_fraunhofer_propagation(optics_model, explicit):
    grid = explicit[0]
    h, w = CONF.psfcam.shape
    q = CONF.psfcam.pixels_per_lambda_over_d
    fgrid = hcipy.CartesianGrid(hcipy.RegularCoords([1 / q, 1 / q], [w, h], [-(w // 2) / q, -(h // 2) / q]))
    ngrid = grid.scaled(1 / D)
    prop = hcipy.FraunhoferPropagator(ngrid, fgrid)
    surface = 0.02 * np.random.default_rng(5).standard_normal(optics_model.dm_shape)
    field = optics_model.amplitude.ravel() * np.exp(1j * optics_model.phase_from_surface(surface).ravel())
    def image(f):
        return np.abs(np.asarray(prop.forward(hcipy.Wavefront(hcipy.Field(f, ngrid), 1.0)).electric_field)) ** 2

    img, flat = image(field), image(optics_model.amplitude.ravel() + 0j)
    ref = (img / flat.max()).reshape(h, w)
    np.testing.assert_allclose(optics_model.psf(surface), ref, atol=1e-4)
    assert optics_model.strehl(np.zeros(optics_model.dm_shape)) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("name,n", [("zernike", 10), ("lwe", 12), ("hadamard", 16)])
def test_modal_bases_are_one_radian_rms_of_pupil_phase(optics_model, name, n):
    modes = optics.modes.basis(optics_model, name, n)
    assert modes.shape == (n, *optics_model.dm_shape) and modes.dtype == np.float32
    for m in modes:
        assert optics_model.phase_rms(m) == pytest.approx(1.0, rel=1e-5)


def test_zernike_modes_reproduce_the_polynomials_over_the_pupil(optics_model, explicit):
    zb = hcipy.make_zernike_basis(10, D, explicit[0], starting_mode=2)
    modes = optics.modes.zernike(optics_model, 10)
    w = optics_model.pupil_weight
    for j, m in enumerate(modes):
        ph = optics_model.pupil_phase(m)
        z = np.asarray(zb.transformation_matrix[:, j])[optics_model.pupil_index]
        ph, z = ph - np.sum(w * ph), z - np.sum(w * z)
        corr = np.sum(w * ph * z) / np.sqrt(np.sum(w * ph ** 2) * np.sum(w * z ** 2))
        assert corr > 0.98, f"Noll {j + 2}: correlation {corr:.4f}"  # DM fitting error ~1% at Noll 11


def test_lwe_pistons_are_flat_on_their_segment(optics_model):
    lwe = optics.modes.lwe(optics_model)
    seg = optics_model.segments.ravel()[optics_model.pupil_index]
    for k in range(4):
        ph = optics_model.pupil_phase(lwe[3 * k])
        core = ph[seg == k + 1]
        others = ph[(seg != k + 1) & (seg > 0)]
        assert np.median(core) > 5 * np.abs(np.median(others))


def test_segments_are_the_four_regions_between_the_spiders(optics_model):
    seg = optics_model.segments
    counts = [int(np.sum(seg == k)) for k in range(1, 5)]
    assert min(counts) > 0.15 * sum(counts)
    assert np.all((seg > 0) == (optics_model.amplitude > 0))
