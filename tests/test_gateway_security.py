"""Zenoh authentication and access control, with real sessions on loopback against the real gateway.

Every test makes its own credential files in a tmp folder (`make_credentials`: random passwords,
mode 0600); nothing secret is in the repository. The stand-in process holds a real parameter
block; the gateway is ``processes.gateway`` on a conf with ``zenoh.access`` on.
"""

import json
import os

import pytest
import zenoh
from looptools import wait_processed
from test_gateway_support import env, free_port, wait_for, zenoh_segments  # noqa: F401  (env is a fixture)

from rtc.cli import main as rtc_main
from rtc.gateway import Client, RefusedError, UnreachableError
from rtc.gateway.security import (
    ENV_CREDENTIALS,
    Credentials,
    SecurityError,
    access_control,
    make_credentials,
    read_credentials,
)
from rtc.gateway.session import client_config, open_session
from rtc.params import ParamBlock, StatusBlock

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(120)]

ROUTER_ID = "a1b2c3d4e5f60718"


@pytest.fixture(autouse=True)
def no_ambient_login(monkeypatch):
    """A login in the caller's environment must not leak into these tests."""
    monkeypatch.delenv(ENV_CREDENTIALS, raising=False)


def _access(creds: dict, **extra) -> dict:
    a = {"enabled": True, "users": str(creds["users"]), "viewers": ["viewer"], "operators": ["operator"]}
    a.update(extra)
    return {"access": a}


@pytest.fixture
def secure(env, tmp_path):
    """A stand-in ctrl and a gateway with access control on; yields (env, credential paths)."""
    creds = make_credentials(tmp_path / "creds", ["viewer", "operator", "gateway"])
    env.reconf(zenoh_extra=_access(creds), stream_specs=[{"name": "modeval", "mode": "batch", "batch": 10}])
    env.start_standin()
    env.start_gateway()
    return env, creds


def _login(creds, user):
    return read_credentials(creds[user])


def _state(env):
    with ParamBlock.open(env.loop, "ctrl") as pb:
        return pb.version, pb.records()


def test_without_credentials_no_session_opens_so_nothing_is_read_or_set(secure):
    env, _ = secure
    before = _state(env)
    with pytest.raises(UnreachableError, match=f"requires a login .*{ENV_CREDENTIALS}"):
        Client(env.loop, [env.endpoint])
    with pytest.raises(zenoh.ZError):  # a raw client session: zenoh refuses the connection
        zenoh.open(client_config([env.endpoint]))
    cfg = client_config([env.endpoint])
    cfg.insert_json5("mode", json.dumps("peer"))  # a peer opens anyway, but its link is refused: it reaches nothing
    with open_session(cfg) as s:
        sub = s.declare_subscriber(f"rtc/{env.loop}/**", zenoh.handlers.RingChannel(8))
        assert list(s.get(f"rtc/{env.loop}/ctrl/param/gain", timeout=1.0)) == []
        assert list(s.get(f"rtc/{env.loop}/ctrl/set/gain", payload=b'{"value": 0.05}', timeout=1.0)) == []
        assert list(s.liveliness().get(f"rtc/{env.loop}/*", timeout=1.0)) == []
        wait_processed(env.loop, "gateway", 5)  # five rounds of telemetry (10 Hz) went out meanwhile
        assert sub.try_recv() is None
    assert _state(env) == before


def test_a_wrong_password_or_an_unknown_user_is_refused(secure, tmp_path):
    env, creds = secure
    for user, pw in (("viewer", "not-the-password"), ("mallory", "whatever")):
        with pytest.raises(UnreachableError, match=f"refused user '{user}'"):
            Client(env.loop, [env.endpoint], credentials=Credentials(user, pw, "test"))
    bad = tmp_path / "bad.login"
    bad.write_text("operator:guess\n")
    bad.chmod(0o600)
    with pytest.raises(UnreachableError, match="refused user 'operator'"):
        Client(env.loop, [env.endpoint], credentials=read_credentials(bad))


def test_a_viewer_reads_telemetry_streams_and_parameters_and_every_set_is_refused(secure):
    env, creds = secure
    before = _state(env)
    with Client(env.loop, [env.endpoint], credentials=_login(creds, "viewer")) as c:
        assert c.get("ctrl", "gain")["value"] == 0.2
        assert [r["name"] for r in c.params("ctrl")] == ["gain", "leak", "loop", "mode_gain", "nmodes"]
        assert c.status()["ctrl"]["state"] == "running"
        wait_for(lambda: "ctrl" in c.live(), 10, "the ctrl token")
        tel = c.subscribe_telemetry("ctrl")
        assert wait_for(lambda: c.recv_telemetry(tel, 0.5), 10, "ctrl telemetry")["proc"] == "ctrl"
        sub = c.subscribe_stream("modeval")
        wait_for(lambda: sub.try_recv(), 10, "a modeval stream message")
        for name, value in (("gain", 0.05), ("loop", True), ("mode_gain", [2, 2, 2, 2, 2])):
            with pytest.raises(RefusedError, match=f"set of ctrl.{name} refused by the gateway's access control: "
                                                   "user 'viewer' may read but not set"):
                c.set("ctrl", name, value)
        with pytest.raises(RefusedError, match="action 'calibrate' refused by the gateway's access control"):
            c.action("calibrate")
        assert c.may_set() is False
        # around the client: raw queries with a payload on every key shape a viewer could try
        for key in (f"rtc/{env.loop}/ctrl/set/gain", f"rtc/{env.loop}/**", f"rtc/{env.loop}/ctrl/**",
                    f"rtc/{env.loop}/*/set/*"):
            replies = list(c.session.get(key, payload=b'{"value": 0.07}', timeout=1.0))
            assert not any(r.ok is not None and b"0.07" in r.ok.payload.to_bytes() for r in replies), key
        [r] = c.session.get(f"rtc/{env.loop}/ctrl/param/gain", payload=b'{"value": 0.07}', timeout=2.0)
        assert r.ok is None and b"read key and takes no payload" in r.err.payload.to_bytes()
        assert c.get("ctrl", "gain")["value"] == 0.2
    assert _state(env) == before
    st = StatusBlock.open(env.loop, "ctrl")
    assert st.snapshot()["extra"]["gain_used"] == pytest.approx(0.2)
    st.close()


def test_an_operator_sets_and_the_process_uses_the_value(secure):
    env, creds = secure
    with Client(env.loop, [env.endpoint], credentials=_login(creds, "operator")) as c:
        assert c.may_set() is True
        assert c.set("ctrl", "gain", 0.05)["value"] == 0.05
        with pytest.raises(RefusedError, match="out of range"):  # still validated
            c.set("ctrl", "gain", 5.0)
        assert c.get("ctrl", "gain")["value"] == 0.05
    st = StatusBlock.open(env.loop, "ctrl")
    wait_for(lambda: st.snapshot()["extra"]["gain_used"] == pytest.approx(0.05), 10, "ctrl to use gain 0.05")
    st.close()


def test_an_operator_session_serves_an_action_that_only_operators_reach(secure):
    env, creds = secure
    calls = []

    def serve(q):
        calls.append(q.payload.to_bytes() if q.payload is not None else b"")
        q.reply(str(q.key_expr), json.dumps({"started": True}))

    with Client(env.loop, [env.endpoint], credentials=_login(creds, "operator")) as server:
        qbl = server.session.declare_queryable(f"rtc/{env.loop}/action/calibrate", serve)
        try:
            with Client(env.loop, [env.endpoint], credentials=_login(creds, "operator")) as o:
                # the gateway answers every action key too ("no action 'calibrate'"): the served
                # action's reply is one of the answers an operator gets, once its declaration is known
                def served() -> list:
                    with pytest.raises(RefusedError, match="no action 'calibrate'"):
                        o.action("calibrate", modes=5)
                    return calls
                wait_for(served, 30, "an operator's action to reach the served queryable")
            assert calls[-1] == b'{"modes": 5}'
            reached = len(calls)
            with Client(env.loop, [env.endpoint], credentials=_login(creds, "viewer")) as v:
                with pytest.raises(RefusedError, match="action 'calibrate' refused by the gateway's access control"):
                    v.action("calibrate", modes=5)
            assert len(calls) == reached  # reachable, by an operator a moment ago; never by the viewer
        finally:
            qbl.undeclare()


def test_the_cli_logs_in_from_the_env_variable_or_the_conf_never_the_command_line(secure, capsys, monkeypatch):
    env, creds = secure
    monkeypatch.setenv(ENV_CREDENTIALS, str(creds["viewer"]))
    code = rtc_main(["set", "ctrl.gain", "0.05", "--conf", str(env.conf)])
    err = capsys.readouterr().err
    assert code == 1 and "access control: user 'viewer' may read but not set" in err
    monkeypatch.delenv(ENV_CREDENTIALS)
    env.reconf(zenoh_extra=_access(creds, credentials=str(creds["operator"])))
    code = rtc_main(["set", "ctrl.gain", "0.05", "--conf", str(env.conf)])
    assert code == 0 and capsys.readouterr().out.strip() == "ctrl.gain = 0.05 (was 0.2)"
    monkeypatch.setenv(ENV_CREDENTIALS, str(creds["viewer"]))  # the env variable wins over the conf
    assert rtc_main(["set", "ctrl.gain", "0.1", "--conf", str(env.conf)]) == 1
    capsys.readouterr()
    for flag in ("--password", "--user", "--credentials"):
        assert rtc_main(["get", "ctrl.gain", flag, "x", "--conf", str(env.conf)]) == 2


def test_a_credentials_file_others_can_read_is_refused(secure, capsys, monkeypatch):
    env, creds = secure
    creds["operator"].chmod(0o640)
    with pytest.raises(SecurityError, match=r"mode 0640 lets the group or others read it; run `chmod 600"):
        read_credentials(creds["operator"])
    monkeypatch.setenv(ENV_CREDENTIALS, str(creds["operator"]))
    assert rtc_main(["get", "ctrl.gain", "--conf", str(env.conf)]) == 1
    assert "mode 0640" in capsys.readouterr().err


def test_the_gateway_refuses_a_users_file_others_can_read(env, tmp_path):
    creds = make_credentials(tmp_path / "creds", ["viewer", "operator"])
    creds["users"].chmod(0o644)
    env.reconf(zenoh_extra=_access(creds))
    p = env.children.start("-m", "processes.gateway", "--conf", str(env.conf))
    assert p.wait(30) == 2
    err = p.stderr.read()
    assert "users file" in err and "mode 0644" in err and "Traceback" not in err


@pytest.mark.parametrize("extra,match", [
    ({"listen": "tcp/0.0.0.0:{port}"}, r"zenoh\.listen = tcp/0\.0\.0\.0:\d+ is off loopback with access control off"),
    ({"connect": ["tcp/192.0.2.7:7448"]}, r"zenoh\.connect\[0\] = tcp/192\.0\.2\.7:7448 is off loopback"),
    ({"listen": "tcp/0.0.0.0:{port}", "access": "ON"}, r"zenoh\.listen = tcp/0\.0\.0\.0:\d+ is off loopback over tcp"),
])
def test_the_gateway_refuses_to_listen_or_connect_off_loopback_without_protection(env, tmp_path, extra, match):
    extra = dict(extra)
    if extra.pop("access", None):
        extra.update(_access(make_credentials(tmp_path / "creds", ["viewer", "operator"])))
    if "listen" in extra:
        extra["listen"] = extra["listen"].format(port=env.port)
    env.reconf(zenoh_extra=extra)
    p = env.children.start("-m", "processes.gateway", "--conf", str(env.conf))
    assert p.wait(30) == 2
    err = p.stderr.read()
    assert str(env.conf) in err and "Traceback" not in err
    import re
    assert re.search(match, err), err


def test_the_insecure_switch_lets_an_unprotected_endpoint_through(env):
    from rtc.config import load
    from rtc.gateway import GatewaySettings

    env.reconf(zenoh_extra={"connect": ["tcp/192.0.2.7:7448"], "insecure": True})
    assert GatewaySettings.from_conf(load(env.conf)).connect == ("tcp/192.0.2.7:7448",)


def test_the_gateway_session_creates_no_zenoh_shared_memory(secure):
    env, creds = secure
    gw = next(p for p in env.children.procs if "processes.gateway" in p.args)
    with Client(env.loop, [env.endpoint], credentials=_login(creds, "operator")) as c:
        c.set("ctrl", "gain", 0.1)
        assert zenoh_segments(gw.pid) == set() and zenoh_segments(os.getpid()) == set()
    assert not [f for f in os.listdir("/dev/shm") if f.endswith(".zenoh") and f"/dev/shm/{f}" in zenoh_segments(gw.pid)]


def test_the_acl_gives_actions_and_sets_to_operators_only():
    acl = access_control("pl0", ("v",), ("o",))
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {tuple(p["subjects"]): set(p["rules"]) for p in acl["policies"]}
    assert acl["default_permission"] == "deny"
    assert "rtc/pl0/action/**" in rules["set-in"]["key_exprs"] and "rtc/pl0/*/set/**" in rules["set-in"]["key_exprs"]
    assert "set-in" in policy[("operators",)] and "set-in" not in policy[("viewers",)]
    assert not any(k.startswith("rtc/pl0/action") or "/set/" in k for k in rules["read-in"]["key_exprs"])


ROUTER = ("-m", "rtc.gateway.router")


def test_through_a_router_the_same_roles_hold(env, tmp_path):
    creds = make_credentials(tmp_path / "creds", ["viewer", "operator", "gateway"])
    router = f"tcp/127.0.0.1:{free_port()}"
    env.reconf(connect=[router], zenoh_extra=_access(creds, gateway_credentials=str(creds["gateway"]),
                                                     router_id=ROUTER_ID))
    r = env.children.start(*ROUTER, "--conf", str(env.conf), "--listen", router)
    assert ROUTER_ID in env.children.wait_line(r, "router:")
    env.start_standin()
    env.start_gateway()
    with pytest.raises(UnreachableError):
        Client(env.loop, [router])
    with Client(env.loop, [router], timeout=3.0, credentials=_login(creds, "viewer")) as c:
        wait_for(lambda: "ctrl" in c.live(), 10, "the ctrl token through the router")
        assert c.get("ctrl", "gain")["value"] == 0.2
        sub = c.subscribe_telemetry("ctrl")
        assert wait_for(lambda: c.recv_telemetry(sub, 0.5), 10, "telemetry through the router")["proc"] == "ctrl"
        with pytest.raises(RefusedError, match="user 'viewer' may read but not set"):
            c.set("ctrl", "gain", 0.05)
    with Client(env.loop, [router], timeout=3.0, credentials=_login(creds, "operator")) as c:
        assert c.set("ctrl", "gain", 0.05)["value"] == 0.05
        assert c.get("ctrl", "gain")["value"] == 0.05


def _openssl(*args, cwd):
    import subprocess

    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_test_certs(folder):
    """A CA and a certificate for 127.0.0.1 signed by it (the recipe of docs/telemetry.md)."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (apt install openssl): the TLS test needs it to make certificates")
    folder.mkdir()
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "2",
             "-subj", "/CN=plwfs-test-ca", "-keyout", "ca.key", "-out", "ca.pem", cwd=folder)
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-subj", "/CN=127.0.0.1", "-keyout", "gw.key", "-out", "gw.csr", cwd=folder)
    (folder / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "gw.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "2",
             "-extfile", "ext.cnf", "-out", "gw.pem", cwd=folder)
    for key in ("ca.key", "gw.key"):
        (folder / key).chmod(0o600)
    return folder


def test_a_tls_endpoint_carries_the_login_and_a_client_without_the_ca_is_refused(env, tmp_path):
    from rtc.gateway.security import TlsFiles

    certs = make_test_certs(tmp_path / "certs")
    creds = make_credentials(tmp_path / "creds", ["viewer", "operator"])
    tls = {"root_ca": str(certs / "ca.pem"), "certificate": str(certs / "gw.pem"), "private_key": str(certs / "gw.key")}
    endpoint = f"tls/127.0.0.1:{env.port}"
    env.reconf(zenoh_extra={"listen": endpoint, "tls": tls, **_access(creds)})
    env.start_standin()
    env.start_gateway()
    with Client(env.loop, [endpoint], credentials=_login(creds, "operator"), tls=TlsFiles(tls["root_ca"])) as c:
        assert c.set("ctrl", "gain", 0.3)["value"] == 0.3
    with pytest.raises(UnreachableError):  # no CA: the client cannot check the gateway's certificate
        Client(env.loop, [endpoint], credentials=_login(creds, "operator"))
    with pytest.raises(UnreachableError):  # plain TCP on the TLS port
        Client(env.loop, [f"tcp/127.0.0.1:{env.port}"], credentials=_login(creds, "operator"), timeout=1.0)
