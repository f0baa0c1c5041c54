# plwfs-rtc: the LWE experiment (rtc exp lwe): the loop controls the 12 low-wind-effect modes (Lin et al., Fig. 4).
# The paper's bench (conf/plwfs.yaml) with another control section; its own calibration folder.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: plwfs.yaml

loop:
  calib_dir: run/pl0/calib-lwe  # calibration products (FITS)

control:
  basis: lwe                    # zernike | lwe | hadamard: the modal basis the loop controls
  nmodes: 12                    # modes of the basis (Noll 2.. for zernike)
