# plwfs-rtc on a real CACAO bench: no camsim. wfsproc takes its frames from the ImageStreamIO stream plcam
# that a camera driver writes ($MILK_SHM_DIR/plcam.im.shm, 40x40 uint16 or float32), and dmcomb writes the
# ImageStreamIO dm00disp (50x50 float32, um of surface) for the DM driver, summing the ImageStreamIO channels
# dm00disp00..11 (CACAO tools offset the DM through them) with the loop's own (docs/cacao.md).
# scripts/start.sh starts the loop and wfsproc waits (state "waiting", naming plcam) until the camera
# exists, and follows a camera stream that is re-created (a driver restart).
#
# Streams: ImageStreamIO ($MILK_SHM_DIR, default /milk/shm): plcam (camera driver -> wfsproc), dm00disp
# (dmcomb -> DM driver), dm00disp00..11 (any CACAO writer -> dmcomb). The project's (/dev/shm): cacaohw_wfsdark,
# cacaohw_wfsref, cacaohw_wfssig, cacaohw_cmat, cacaohw_modeval, cacaohw_modecmd, cacaohw_dmmodes, dm00disp
# (dmcomb -> logger), dm00disp00..11 (ctrl 01, scans 02, disturb 03, probes 04). The optics section describes
# the bench for the calibration's modal basis and the DM geometry; the detector's shape and dtype must be the
# camera's.
# Where the ports fall on the camera is measured, not assumed: rtc calib ports (docs/bench.md) finds them in
# camera.roi (the whole frame by default) and loads their masks; rtc calib all runs it first on this conf.
# conf/cacao.yaml otherwise: the same edges, with no camsim.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: cacao.yaml

loop:
  name: cacaohw               # loop name: prefix of every stream ({name}_wfsim, ...) and zenoh key (rtc/{name}/...)
  run_dir: run/cacaohw          # pid files, logs, recordings; relative paths are from the repo root
  calib_dir: run/cacaohw/calib  # calibration products (FITS)

zenoh:
  listen: tcp/127.0.0.1:7462    # where the gateway's peer session listens

camera:
  simulate: false               # no camsim: a camera driver writes camera.stream
