# plwfs-rtc on CACAO's streams, simulated: the paper's bench (conf/plwfs.yaml) with both edges of the
# loop in ImageStreamIO form (docs/cacao.md). camsim writes the camera to the ImageStreamIO stream plcam
# ($MILK_SHM_DIR/plcam.im.shm, 40x40) and reads the DM from the ImageStreamIO dm00disp (50x50 float32),
# which dmcomb writes, summing the ImageStreamIO channels dm00disp00..11 (CACAO tools offset the DM
# through them) with the loop's own. Everything in between is as on the default conf.
#
# Streams: ImageStreamIO ($MILK_SHM_DIR, default /milk/shm): plcam (camsim -> wfsproc), dm00disp (dmcomb ->
# camsim, a DM driver, shmimview), dm00disp00..11 (any CACAO writer -> dmcomb). The project's (/dev/shm):
# cacao_wfsdark, cacao_wfsref, cacao_wfssig, cacao_cmat, cacao_modeval, cacao_modecmd, cacao_dmmodes,
# cacao_psfim, dm00disp (dmcomb -> psfcam, logger), dm00disp00..11 (ctrl 01, scans 02, disturb 03, probes 04).
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: plwfs.yaml

loop:
  name: cacao                 # loop name: prefix of every stream ({name}_wfsim, ...) and zenoh key (rtc/{name}/...)
  run_dir: run/cacao            # pid files, logs, recordings; relative paths are from the repo root
  calib_dir: run/cacao/calib    # calibration products (FITS)

optics:
  detector:
    dtype: uint16               # float32 or uint16 (ADU = e-, clipped at 65535): CACAO cameras are uint16

zenoh:
  listen: tcp/127.0.0.1:7461    # where the gateway's peer session listens

camera:                         # the loop's camera input (rtc/edges.py)
  source: isio                  # wfsproc reads the ImageStreamIO stream camera.stream
  simulate: true                # camsim runs and writes camera.stream
  stream: plcam                 # $MILK_SHM_DIR/plcam.im.shm, shape and dtype of optics.detector
  semindex: -1                  # ImageStreamIO semaphore wfsproc asks for (-1: the first free one)
                                # (source replay: replay, replay_stream, replay_loop, replay_recorded_rate)

dm:                             # the loop's DM output
  isio: true                    # dmcomb writes ImageStreamIO dm00disp and sums ImageStreamIO dm00disp00..11
