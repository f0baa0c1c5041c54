# plwfs-rtc: the bench over its band: camsim renders the 1550 +- 50 nm filter in five sub-bands
# and integrates 4 DM samples per exposure (rtc.optics.bandkernel, docs/model.md). conf/plwfs.yaml otherwise;
# its own calibration folder. `rtc model build --conf conf/band.yaml` builds the band model's cache too.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: plwfs.yaml

loop:
  calib_dir: run/pl0/calib-band # calibration products (FITS): the band camera's response is its own

optics:
  camera: band                  # camsim's camera: band (BandCamera) | mono (CameraKernel at wavelength_um)
  band_um: [1.51, 1.53, 1.55, 1.57, 1.59]  # um, sub-band centres: the filter in five 20 nm bins
  band_weights: [1.0, 1.0, 1.0, 1.0, 1.0]  # relative photons per sub-band (flat spectrum)
  exposure_samples: 4           # DM samples integrated per exposure (a period / 4 apart; the bench's camera integrates)
