"""The live dashboard of a loop: a Bokeh server, a zenoh client of the gateway (docs/dashboard.md).

``scripts/dashboard.sh [CONF]`` (``python -m rtc.dashboard --conf CONF``) serves it on the conf's
``dashboard.listen`` (http://127.0.0.1:8765/ by default). `hub` gathers what the loop publishes
(one zenoh client per server), `page` draws one browser page of it, `analysis` computes the strip
charts, PSDs and rejection, `access` opens the session as the CLI does and tells the role.
"""
