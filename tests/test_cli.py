"""The ``rtc`` command line against a real gateway and stand-in process; its errors and exit codes."""

import importlib
import json
import subprocess
import sys

import pytest
from test_gateway_support import ROOT, env  # noqa: F401  (env is a fixture)

from rtc.cli import COMMANDS, main
from rtc.cli.params import parse_value


def run(env, *argv, capsys):
    code = main([*argv, "--conf", str(env.conf)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def loop_env(env):
    env.start_standin()
    env.start_gateway()
    return env


# ---------------------------------------------------------------- no gateway needed
def test_every_subcommand_in_the_table_registers_a_parser():
    for name, target in COMMANDS.items():
        module, _, func = target.partition(":")
        assert callable(getattr(importlib.import_module(module), func)), name


@pytest.mark.parametrize("text,value", [("0.05", 0.05), ("true", True), ("[1, 2]", [1, 2]), ("-3", -3), ("high", "high")])
def test_a_value_is_parsed_as_json_and_a_bare_word_stays_a_string(text, value):
    assert parse_value(text) == value


@pytest.mark.parametrize("argv,code,match", [
    (["set", "ctrl.gain"], 2, "required: VALUE"),
    (["get", "gain"], 2, "expected PROC.PARAM"),
    (["frobnicate"], 2, "invalid choice"),
    (["get", "ctrl.gain", "--timeout", "0"], 2, "must be > 0"),
    (["set", "ctrl.gain", "NaN"], 1, "not finite"),
    (["set", "ctrl.gain", "1" + "0" * 5000], 1, "VALUE of 5001 characters refused"),
    (["get", "ctrl.gain", "--connect", "tcp/127.0.0.1:99999"], 2, "--connect 'tcp/127.0.0.1:99999': port"),
    (["get", "ctrl.gain", "--connect", "ftp/127.0.0.1:21"], 2, "scheme 'ftp' is not one of"),
])
def test_a_bad_command_line_is_one_line_and_a_non_zero_exit(env, capsys, argv, code, match):
    got, out, err = run(env, *argv, capsys=capsys)
    assert got == code and match in err and len(err.strip().splitlines()) == 1 and out == ""


@pytest.mark.multiproc
def test_an_unreachable_gateway_is_one_line_and_exit_code_3(env, capsys):
    code, out, err = run(env, "status", capsys=capsys)
    assert code == 3 and "cannot reach the gateway" in err and env.endpoint in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.multiproc
def test_the_console_entry_prints_no_traceback_for_a_missing_conf(tmp_path):
    p = subprocess.run([sys.executable, "-m", "rtc.cli", "status", "--conf", str(tmp_path / "none.yaml")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "no such conf file" in p.stderr and "Traceback" not in p.stderr


# ---------------------------------------------------------------- with a running gateway
@pytest.mark.multiproc
def test_status_lists_each_process_alive_with_its_rate(loop_env, capsys):
    code, out, _ = run(loop_env, "status", "--json", capsys=capsys)
    rows = json.loads(out)
    assert code == 0 and set(rows) == {"ctrl", "gateway"}
    assert rows["ctrl"]["alive"] and rows["ctrl"]["token"] and rows["ctrl"]["state"] == "running"
    assert rows["ctrl"]["rate_hz"] > 0 and "missed_frames" in rows["ctrl"]
    code, out, _ = run(loop_env, "status", capsys=capsys)
    assert code == 0 and "ctrl" in out and "running" in out and "missed" in out


@pytest.mark.multiproc
def test_set_then_get_shows_the_new_value_and_the_old_one(loop_env, capsys):
    code, out, _ = run(loop_env, "set", "ctrl.gain", "0.05", capsys=capsys)
    assert code == 0 and out.strip() == "ctrl.gain = 0.05 (was 0.2)"
    code, out, _ = run(loop_env, "get", "ctrl.gain", "--json", capsys=capsys)
    assert code == 0 and json.loads(out)["value"] == 0.05
    code, out, _ = run(loop_env, "set", "ctrl.mode_gain", "[1, 2, 3, 4, 5]", "--json", capsys=capsys)
    assert code == 0 and json.loads(out)["value"] == [1, 2, 3, 4, 5] and json.loads(out)["previous"] == [1] * 5


@pytest.mark.multiproc
@pytest.mark.parametrize("argv,match", [
    (["set", "ctrl.gain", "7"], "out of range"),
    (["set", "ctrl.gain", "high"], "string"),
    (["set", "ctrl.nmodes", "3"], "read-only"),
    (["get", "ctrl.gian"], "no parameter 'gian'"),
    (["params", "camsim"], "no process 'camsim'"),
    (["set", "ctrl.gain", "1" + "0" * 400], "(401 characters) refused: expected a finite number in [0.0, 2.0] (out of range)"),
    (["set", "ctrl.mode_gain", "[1, 1, 1e999, 1, 1]"], "not finite"),
])
def test_a_refused_request_is_one_line_exit_1_and_changes_nothing(loop_env, capsys, argv, match):
    code, out, err = run(loop_env, *argv, capsys=capsys)
    assert code == 1 and match in err and len(err.strip().splitlines()) == 1 and out == ""
    code, out, _ = run(loop_env, "get", "ctrl.gain", "--json", capsys=capsys)
    assert json.loads(out)["value"] == 0.2


@pytest.mark.multiproc
def test_params_lists_every_parameter(loop_env, capsys):
    code, out, _ = run(loop_env, "params", "ctrl", "--json", capsys=capsys)
    assert code == 0 and [r["name"] for r in json.loads(out)] == ["gain", "leak", "loop", "mode_gain", "nmodes"]
    code, out, _ = run(loop_env, "params", "ctrl", capsys=capsys)
    assert code == 0 and "leaky-integrator gain" in out and "read-only" in out


@pytest.mark.multiproc
def test_watch_json_prints_one_telemetry_record_per_line(loop_env, capsys):
    code, out, _ = run(loop_env, "watch", "ctrl", "--json", "--count", "3", "--seconds", "20", capsys=capsys)
    lines = [json.loads(line) for line in out.splitlines()]
    assert code == 0 and len(lines) == 3 and all(r["proc"] == "ctrl" for r in lines)


@pytest.mark.multiproc
def test_watch_draws_the_table_until_its_deadline(loop_env, capsys):
    code, out, _ = run(loop_env, "watch", "--seconds", "0.5", capsys=capsys)
    assert code == 0 and "ctrl" in out and "gateway" in out


def test_access_init_makes_private_credential_files_and_overwrites_nothing(tmp_path, capsys):
    import stat

    conf = ROOT / "conf" / "secure.yaml"
    assert main(["access", "init", "--conf", str(conf), "--dir", str(tmp_path / "c")]) == 0
    made = {p.name: p for p in (tmp_path / "c").iterdir()}
    assert sorted(made) == ["gateway.login", "operator.login", "users", "viewer.login"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in made.values())
    assert stat.S_IMODE((tmp_path / "c").stat().st_mode) == 0o700
    users = dict(line.split(":", 1) for line in made["users"].read_text().split())
    assert made["viewer.login"].read_text().strip() == f"viewer:{users['viewer']}" and len(users["viewer"]) >= 24
    before = made["users"].read_text()
    capsys.readouterr()
    assert main(["access", "init", "--conf", str(conf), "--dir", str(tmp_path / "c")]) == 1
    assert "exists; remove it first (nothing was written)" in capsys.readouterr().err
    assert made["users"].read_text() == before
