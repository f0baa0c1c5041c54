"""The 50x50 DM: actuator geometry and separable Gaussian influence functions (numpy only).

The influence function of an actuator is the Gaussian of hcipy's
`make_gaussian_influence_functions` (value ``coupling`` at the neighbouring actuator, so
sigma = pitch / sqrt(-2 ln coupling)). A 2-D Gaussian is the product of two 1-D Gaussians, so the
surface on the pupil grid is ``B @ S @ B.T`` with ``B`` (pupil samples x actuators): two small
matrix products instead of a 2500-column influence matrix. hcipy truncates its Gaussian at 3
pitches (value coupling**9 = 4e-8 of the peak); this model does not, a difference below 1e-7 of
an actuator's stroke (checked in tests/test_optics_model.py against hcipy's DeformableMirror).
"""

from __future__ import annotations

import numpy as np

__all__ = ["actuator_coordinates", "pupil_coordinates", "influence_matrix", "influence_sigma"]


def pupil_coordinates(samples: int, diameter_m: float) -> np.ndarray:
    """Pixel centres of the pupil grid along one axis, m (hcipy's make_pupil_grid convention)."""
    return (np.arange(samples) - (samples - 1) / 2) * (diameter_m / samples)


def actuator_coordinates(actuators: int, actuators_across_pupil: float, diameter_m: float) -> np.ndarray:
    """Actuator centres along one axis, m, centred on the pupil, pitch = D / actuators_across_pupil."""
    pitch = diameter_m / actuators_across_pupil
    return (np.arange(actuators) - (actuators - 1) / 2) * pitch


def influence_sigma(pitch_m: float, coupling: float) -> float:
    """Gaussian sigma, m, of an influence function worth ``coupling`` at one pitch."""
    if not 0 < coupling < 1:
        raise ValueError(f"optics.dm.coupling = {coupling!r}; allowed 0 < coupling < 1")
    return pitch_m / np.sqrt(-2 * np.log(coupling))


def influence_matrix(samples: int, diameter_m: float, actuators: int, actuators_across_pupil: float,
                     coupling: float) -> np.ndarray:
    """1-D influence matrix ``B`` so that surface(pupil) = B @ S @ B.T.

    Parameters
    ----------
    samples : int
        Pupil samples across the diameter.
    diameter_m : float, m
        Pupil diameter.
    actuators : int
        Actuators across the DM (the DM is actuators x actuators).
    actuators_across_pupil : float
        Actuators across the pupil diameter (sets the pitch).
    coupling : float
        Influence-function value at the neighbouring actuator.

    Returns
    -------
    ndarray (samples, actuators) float64
        ``B[i, j]`` = 1-D Gaussian of actuator j at pupil sample i (peak 1).
    """
    x = pupil_coordinates(samples, diameter_m)
    a = actuator_coordinates(actuators, actuators_across_pupil, diameter_m)
    sigma = influence_sigma(diameter_m / actuators_across_pupil, coupling)
    return np.exp(-0.5 * ((x[:, None] - a[None, :]) / sigma) ** 2)
