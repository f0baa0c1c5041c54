"""Reaching the loop from another machine: client -> zenoh router <- gateway, on loopback.

The topology of docs/telemetry.md, with three sessions on three ports: a router listening on
port R, the gateway listening on its own port G and connecting to R, and a client that knows
only R. Everything the CLI does (get, set, params, status, liveliness, telemetry) goes
through the router.
"""

import pytest
from test_gateway_support import env, free_port, wait_for  # noqa: F401  (env is a fixture)

from rtc.gateway import Client, RefusedError

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(90)]

ROUTER = """
import signal, sys, threading
from rtc.gateway.session import open_session, router_config
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with open_session(router_config([sys.argv[1]]), "router") as s:
    print("router", s.info.zid(), flush=True)
    stop.wait()
"""


def test_a_client_reaches_the_gateway_through_a_router(env):
    router = f"tcp/127.0.0.1:{free_port()}"
    r = env.children.start("-c", ROUTER, router)
    env.children.wait_line(r, "router")
    env.reconf(connect=[router], stream_specs=[{"name": "modeval", "mode": "batch", "batch": 25}])
    env.start_standin()
    env.start_gateway()
    assert router != env.endpoint
    with Client(env.loop, [router], timeout=3.0) as c:
        wait_for(lambda: "ctrl" in c.live(), 10, "the ctrl token through the router")
        assert c.get("ctrl", "gain")["value"] == 0.2
        assert c.set("ctrl", "gain", 0.05)["value"] == 0.05
        with pytest.raises(RefusedError, match="out of range"):
            c.set("ctrl", "gain", 3.0)
        assert c.get("ctrl", "gain")["value"] == 0.05
        assert len(c.params("ctrl")) == 5
        assert c.status()["ctrl"]["state"] == "running"
        sub = c.subscribe_telemetry("ctrl")
        msg = wait_for(lambda: c.recv_telemetry(sub, 0.5), 10, "ctrl telemetry through the router")
        assert msg["proc"] == "ctrl" and msg["extra"]["gain_used"] == pytest.approx(0.05)
        stream = c.subscribe_stream("modeval")  # the gateway publishes a stream only while one matches: across the router too
        wait_for(lambda: stream.try_recv(), 10, "a modeval message through the router")
