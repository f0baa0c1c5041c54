"""Atmospheric turbulence behind a first-stage AO loop, plus NCPA drifts: the pupil phase camsim adds.

`rtc.atmo.screens`: von Karman frozen-flow layers and the first stage's modal rejection, as
precomputed periodic screens, and the theory of their variance; `rtc.atmo.residual`: the seeded
per-frame generator (numba interpolation) and its conf (``aores`` section).
"""

from rtc.atmo.residual import AOResidual, AtmoParams, params_from_conf, pupil_rms, strehl
from rtc.atmo.screens import FirstStage, layer_r0, strip_screen, theory_variance

__all__ = ["AOResidual", "AtmoParams", "params_from_conf", "pupil_rms", "strehl", "FirstStage", "layer_r0",
           "strip_screen", "theory_variance"]
