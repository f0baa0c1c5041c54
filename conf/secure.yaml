# plwfs-rtc: the Lin et al. (Subaru/SCExAO) photonic-lantern WFS bench, with zenoh access control on.
# conf/plwfs.yaml with the zenoh section extended (docs/telemetry.md, "Security"): every zenoh session
# logs in (zenoh's user/password), a viewer reads telemetry, streams and parameters, an operator also
# sets. Make the credential files once (random passwords, mode 0600, nothing overwritten):
#     rtc access init --conf conf/secure.yaml
# then `rtc status --conf conf/secure.yaml` logs in as zenoh.access.credentials, or as the file named
# by $RTC_ZENOH_CREDENTIALS (e.g. ~/.config/plwfs-rtc/viewer.login). Never a password on a command line.
# Every value carries its unit. Loading validates every key (rtc/config.py holds the schema):
# a missing, unknown, mistyped or out-of-range value stops the load with one line naming it.
# `base:` the conf this one is: its keys are the base's, with the ones below on top (a mapping key by key,
# anything else, a list too, replaced whole).
base: plwfs.yaml

zenoh:
  listen: tcp/127.0.0.1:7447    # where the gateway's peer session listens (loopback; off it, use tls/ and zenoh.tls)
  connect: []                   # a router for remote clients (then set access.gateway_credentials and access.router_id)
  insecure: false               # true: allow endpoints off loopback without access control or TLS (never on a shared network)
  access:
    enabled: true               # zenoh user/password authentication and access control, default deny
    users: ~/.config/plwfs-rtc/users            # user:password lines (zenoh's dictionary), mode 0600: the gateway's and a router's
    viewers: [viewer]           # read telemetry, streams, parameters
    operators: [operator]       # also set parameters and run actions (calibrate, record, disturbance)
    credentials: ~/.config/plwfs-rtc/operator.login  # this machine's client login (user:password, 0600); $RTC_ZENOH_CREDENTIALS wins
    gateway_credentials: ~/.config/plwfs-rtc/gateway.login  # the gateway's login to a router (only with connect)
  tls:                          # for tls/ endpoints (a link off the machine): PEM files, see docs/telemetry.md
    root_ca: ""                 # CA certificate that signed every certificate ("" : no TLS)
    certificate: ""             # this session's certificate
    private_key: ""             # its private key, mode 0600
    mtls: false                 # true: the connecting side shows a certificate too
