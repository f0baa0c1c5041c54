# plwfs-rtc: the dynamic experiment (rtc exp dynamic): 12 SVD control modes of 20 Zernikes (Lin et al., Fig. 3).
# The paper's bench (conf/plwfs.yaml) with another control section; its own calibration folder.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: plwfs.yaml

loop:
  calib_dir: run/pl0/calib-dynamic  # calibration products (FITS)

control:
  nmodes: 20                    # modes of the basis (Noll 2.. for zernike)
  svd_modes: 12                 # 0: Tikhonov pseudo-inverse of all modes; N > 0: keep N SVD control modes
