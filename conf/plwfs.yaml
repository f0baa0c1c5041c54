# plwfs-rtc: the Lin et al. (Subaru/SCExAO) photonic-lantern WFS bench.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# The other confs here build on this one (`base: plwfs.yaml`): a value changed here changes theirs too.

loop:
  name: pl0                     # loop name: prefix of every stream ({name}_wfsim, ...) and zenoh key (rtc/{name}/...)
  dm_index: 0                   # DM number NN in the dm{NN}disp streams
  rate_hz: 1000.0               # camera frame rate, Hz (camsim is the clock)
  readout_latency_frames: 2.2   # frames between the DM sample and the frame's release; with the mean
                                # half-frame wait of a poke for the next sample, the loop latency is ~2.7 ms
  seed: 20240601                # master seed (lantern unitary, photon/read noise, disturbances)
  rt_priority: 20               # SCHED_FIFO priority (1-99) of the real-time processes; 0 = ordinary
                                # time-sharing. Needs root or CAP_SYS_NICE; without it the process warns and runs
                                # time-shared
  camsim_cpus: []               # CPUs camsim (the clock) is pinned to; [] = any (e.g. [0] on a 2-CPU machine)
  chain_cpus: []                # CPUs of the other RT processes; [] = any (e.g. [1]; docs/performance.md measures it)
  supervise: false              # true: a supervisor restarts a dead RT process by itself, logs and counts it
  standby: false                # true: a hot standby beside each RT process (kernels loaded, blocked on its
                                # death) takes over in milliseconds; starts the supervisor too (docs/reliability.md)
  run_dir: run/pl0              # pid files, logs, recordings; relative paths are from the repo root
  calib_dir: run/pl0/calib      # calibration products (FITS)
  cache_dir: cache              # optical-model cache, keyed by the hash of the optics section

optics:
  wavelength_um: 1.55           # um, centre of the 1550 +- 50 nm filter
  pupil_samples: 128            # pupil samples across the diameter (see docs/model.md for why)
  pupil_diameter_m: 7.95        # m, Subaru/SCExAO pupil diameter
  dm:
    actuators: 50               # actuators across (50x50 grid)
    actuators_across_pupil: 45  # actuators across the pupil diameter
    coupling: 0.15              # influence-function value at the neighbouring actuator (Gaussian)
    stroke_um: 1.0              # um, largest |surface| any actuator may be sent (the DM's safe stroke)
  lantern:
    ports: 19                   # single-mode outputs; the entrance admits exactly this many LP modes
    core_na: 0.14               # numerical aperture of the few-mode entrance (step index)
    f_number: 5.0               # focal ratio of the injection into the lantern
    offset_lambda_over_d: [0.0, 0.0]  # lantern position in the focal plane, lambda/D (x, y)
    transfer: haar              # "haar": Haar-random 19x19 unitary from the seed, or a path to a .npy file
    drift_per_day: 0.05         # rad/day: Frobenius norm of the Hermitian generator of the lantern's
                                # slow drift, U(t) = U0 expm(i r t H) (rtc/optics/drift.py; camsim param drift_days)
  detector:
    shape: [40, 40]             # pixels (rows, cols) of the WFS camera window
    spot_pitch_px: 7.0          # px between neighbouring output spots (hexagonal grid)
    spot_sigma_px: 0.8          # px, Gaussian sigma of each output spot
    flux_photons: 2.0e+5        # photons per frame, all ports together, flat wavefront, source on
    read_noise_e: 0.6           # e- RMS per pixel per frame
    dark_e: 20.0                # e- per pixel per frame (dark current + bias)
    noise: true                 # false: noiseless frames (tests, model checks)
    dtype: float32              # float32 or uint16 (ADU = e-, clipped at 65535)

control:
  basis: zernike                # zernike | lwe | hadamard: the modal basis the loop controls
  nmodes: 5                     # modes of the basis (Noll 2.. for zernike)
  svd_modes: 0                  # 0: Tikhonov pseudo-inverse of all modes; N > 0: keep N SVD control modes
  regularisation: 0.1           # Tikhonov regularisation, relative to the largest singular value
  gain: 0.2                     # leaky-integrator gain
  leak: 0.99                    # leaky-integrator leak (1 = pure integrator)
  divergence_rad: 3.0           # rad RMS of modal command above which the watchdog opens the loop

calibration:
  amplitude_rad: 0.05           # rad RMS of each push-pull probe
  cycles: 3                     # push-pull cycles per mode
  settle_frames: 5              # frames dropped after each probe change (> loop latency)
  average_frames: 10            # frames averaged per push or pull
  dark_frames: 500              # frames averaged for the dark
  ref_frames: 500               # frames averaged for the reference

disturb:                        # processes.disturb: writes dm{NN}disp03, one step per camera frame
  basis: zernike                # zernike (Noll 2..) | lwe | hadamard
  nmodes: 20                    # modes of the basis it can drive (length of its amplitude/static params)
  modes: 7                      # the first N of them get amplitude_rad at start (the paper: 7 Zernikes)
  tc_frames: 1000.0             # frames, AR(1) decorrelation time t_c (the paper: 1000 frames = 1 s)
  amplitude_rad: 0.05           # rad RMS per driven mode (the paper: 0.05)
  enabled: true                 # start writing at once (false: the channel stays flat until the param `on` is set)

logger:                         # processes.logger: full-rate recordings under {run_dir}/rec/
  streams: [wfssig, modeval, modecmd]  # short names ({loop}_NAME) or full names (dm00disp)
  seconds: 10.0                 # s per recording (0: use frames)
  frames: 0                     # frames of the first stream per recording (0: use seconds)
  history: 500                  # frames kept in each logged stream's history ring (lossless recording; 0: none)

  # the flight recorder (rtc/flight; docs/telemetry.md): while the logger runs, every frame of these streams
  flight: true                  # record continuously into {run_dir}/flight
  flight_streams: [wfsim, wfssig, modeval, modecmd, dmdisp]  # dmdisp: the DM (dm{NN}disp)
  codec: blosc2                 # blosc2 (shuffle + zstd), zstd, lz4 or none: docs/telemetry.md measures them
  level: 1                      # compression level
  chunk_frames: 512             # frames per compressed chunk (or 1 s of frames, whichever first)
  rotate_mb: 10.0               # MB: a segment file is closed at this size ...
  rotate_s: 600.0               # s: ... or this age
  keep_gb: 20.0                 # GB the flight folder may hold: the oldest segments go first
  keep_days: 7.0                # days a segment is kept at most
  min_free_gb: 2.0              # GB: below this free on the disk the recorder stops (and says so); the loop goes on
  trigger_s: 5.0                # s kept before and after a mark, alarm, watchdog or process death, beyond retention

telemetry:                      # the telemetry database (rtc/telemetry/db.py), written by the gateway
  database: ""                  # "": SQLite {run_dir}/telemetry.sqlite; or postgresql://user@host/dbname
  keep_days: 90.0               # days of rows kept
  batch_s: 1.0                  # s between batched writes
  sample_s: 1.0                 # s between two telemetry records kept per process (0: all, at telemetry_hz)

alarms:                         # rules on telemetry (rtc/telemetry/alarms.py); priority 1 is the most urgent
  - {name: dm_peak, when: "ctrl.dm_peak_frac >= 0.98", for_s: 0.05, priority: 1, action: open_loop,
     doc: "the loop channel at 98 % of the stroke for 50 ms: ctrl opens the loop on the frame"}
  - {name: residual, when: "mvm.residual_rms > 0.5", for_s: 2.0, priority: 3, action: warn}
  - {name: silent, when: "*.heartbeat_age_s > 1.0", for_s: 0.0, priority: 2, action: warn,
     doc: "a process has not beaten for 1 s"}
  - {name: camera_rate, when: "camsim.rate_hz off 5% of loop.rate_hz", for_s: 2.0, priority: 2, action: warn}
  - {name: disk_full, when: "logger.flight_paused > 0", for_s: 0.0, priority: 2, action: warn,
     doc: "the flight recorder stopped: disk nearly full"}
  - {name: frames_lost, when: "logger.flight_lost > 0", for_s: 0.0, priority: 3, action: warn}

psfcam:
  rate_hz: 50.0                 # Hz, focal-plane monitoring camera rate
  shape: [64, 64]               # pixels
  pixels_per_lambda_over_d: 4.0 # sampling of the PSF image

zenoh:
  listen: tcp/127.0.0.1:7447    # where the gateway's peer session listens
  connect: []                   # endpoints to connect to (a router, for remote clients)
  telemetry_hz: 10.0            # Hz, status publication rate
  streams:                      # streams the gateway republishes on rtc/{loop}/stream/{name}
    - {name: modeval, mode: batch, batch: 100, history: 2000}  # every frame, 100 a message; history: frames kept in the stream for the gateway (2 s at 1 kHz)
    - {name: wfssig, mode: decimate, every: 50}  # one frame in 50
    - {name: modecmd, mode: batch, batch: 100, history: 2000}  # the integrator state, every frame (dashboard strip charts)

dashboard:                      # scripts/dashboard.sh: the live web page (docs/dashboard.md), a zenoh client of the gateway
  listen: 127.0.0.1:8765        # host:port of its web server; loopback only unless you mean otherwise
  image_hz: 5.0                 # Hz, camera and DM images the gateway publishes while a dashboard is subscribed
  views: [wfsim, dmdisp]        # streams published as images: loop streams without the prefix; dmdisp = the DM (dm{NN}disp); the DM channels dmdisp00..11 are published too, while a page shows one
