"""Control math, on plain numpy arrays: control matrices, the leaky integrator, the rejection
transfer-function model, the AR(1) disturbance and push-pull response estimation."""

from rtc.control.ar1 import AR1
from rtc.control.cmat import ControlModes, svd_control_modes, tikhonov_pinv
from rtc.control.integrator import STATUS, LeakyIntegrator, all_finite, clip_stroke, integrate, modes_to_dm
from rtc.control.psd import psd, rejection_from_psd
from rtc.control.pushpull import hadamard_decode, hadamard_probes, response_matrix
from rtc.control.tf import rejection, static_rejection, static_residual, zero_db_frequency

__all__ = ["AR1", "ControlModes", "svd_control_modes", "tikhonov_pinv", "LeakyIntegrator", "STATUS",
           "all_finite", "clip_stroke", "integrate", "modes_to_dm", "hadamard_decode", "hadamard_probes",
           "response_matrix", "psd", "rejection_from_psd", "rejection", "static_rejection", "static_residual", "zero_db_frequency"]
