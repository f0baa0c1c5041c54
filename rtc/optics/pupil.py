"""The SCExAO pupil on the simulation grid: amplitude and the four segments between the spiders.

Build-time only (imports hcipy). The pupil is hcipy's SCExAO geometry (Subaru 7.95 m, central
obstruction 30.7 % of the diameter, four spiders), without the masks of the dead actuators of
SCExAO's 2k DM (the bench's 50x50 DM has none). Pixels are supersampled 4x so spider and rim
pixels carry grey values (their area fraction), which keeps the model's geometry independent of
where the grid happens to fall.
"""

from __future__ import annotations

import numpy as np

__all__ = ["make_pupil", "SUPERSAMPLING"]

SUPERSAMPLING = 4  # sub-samples per pupil pixel along each axis when evaluating the aperture


def make_pupil(samples: int, diameter_m: float):
    """The pupil grid, its amplitude and its segment labels.

    Parameters
    ----------
    samples : int
        Pupil samples across the diameter (the grid spans exactly the diameter).
    diameter_m : float, m
        Pupil diameter; the SCExAO geometry is scaled to it.

    Returns
    -------
    grid : hcipy.CartesianGrid
        The pupil grid, in m, ``samples`` x ``samples``.
    amplitude : ndarray (samples, samples) float64
        Transmission in [0, 1] (area fraction of each pixel), rows = y, columns = x.
    segments : ndarray (samples, samples) int8
        0 outside the pupil, 1..4 the segment between spiders, numbered counter-clockwise by
        the angle of the segment's centroid, starting from +x.
    """
    import hcipy
    from scipy import ndimage

    grid = hcipy.make_pupil_grid(samples, diameter_m)
    gen = hcipy.make_scexao_aperture(normalized=True, with_spiders=True, with_masks=False)
    amplitude = hcipy.evaluate_supersampled(gen, grid.scaled(1 / diameter_m), SUPERSAMPLING)
    amplitude = np.asarray(amplitude, dtype=np.float64).reshape(samples, samples)

    # Segments: connected regions of the clearly transmitting pixels, then grey edge pixels
    # are given the label of the nearest labelled pixel.
    labels, count = ndimage.label(amplitude > 0.5)
    if count != 4:
        raise RuntimeError(f"SCExAO pupil at {samples} samples has {count} segments, expected 4; "
                           "use more optics.pupil_samples")
    _, (iy, ix) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    nearest = labels[iy, ix]
    x = grid.x.reshape(samples, samples)
    y = grid.y.reshape(samples, samples)
    angles = [np.arctan2(y[labels == k].mean(), x[labels == k].mean()) % (2 * np.pi) for k in range(1, 5)]
    order = np.argsort(angles)
    segments = np.zeros((samples, samples), dtype=np.int8)
    for new, old in enumerate(order, start=1):
        segments[(nearest == old + 1) & (amplitude > 0)] = new
    return grid, amplitude, segments
