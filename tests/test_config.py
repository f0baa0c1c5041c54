"""The conf loader: the default conf loads, and every kind of bad file stops with one clear line."""

import re

import pytest
import yaml

from rtc import config
from rtc.errors import ConfigError

DEFAULT = config.DEFAULT_CONF.read_text()


def _with(dotted: str, value) -> str:
    data = yaml.safe_load(DEFAULT)
    node = data
    *parents, leaf = dotted.split(".")
    for k in parents:
        node = node[k]
    node[leaf] = value
    return yaml.safe_dump(data)


def _without(dotted: str) -> str:
    data = yaml.safe_load(DEFAULT)
    node = data
    *parents, leaf = dotted.split(".")
    for k in parents:
        node = node[k]
    del node[leaf]
    return yaml.safe_dump(data)


def test_default_conf_loads_with_the_papers_loop_values():
    c = config.load()
    assert (c.control.gain, c.control.leak, c.control.regularisation) == (0.2, 0.99, 0.1)
    assert c.loop.rate_hz == 1000.0 and c.optics.wavelength_um == 1.55
    assert c.optics.dm.actuators == 50 and c.optics.lantern.ports == 19
    assert c.path == config.DEFAULT_CONF.resolve()


def test_relative_run_dir_resolves_against_the_project_root():
    c = config.load()
    assert c.loop.run_dir == config.PROJECT_ROOT / "run" / "pl0"


def test_conf_is_read_only():
    c = config.load()
    with pytest.raises(AttributeError, match="read-only"):
        c.control.gain = 5


def test_not_yaml_names_the_file_and_line():
    with pytest.raises(ConfigError, match=r"bad\.yaml, line \d+: not valid YAML"):
        config.loads("loop: [1, 2\n", "bad.yaml")


def test_missing_key_is_named():
    with pytest.raises(ConfigError, match=r"missing key 'control\.leak'"):
        config.loads(_without("control.leak"), "x.yaml")


def test_unknown_key_is_named_with_a_suggestion():
    text = DEFAULT.replace("  leak: 0.99", "  leek: 0.99")
    with pytest.raises(ConfigError, match=r"line \d+: unknown key 'control\.leek' \(did you mean 'leak'\?\)"):
        config.loads(text, "conf/plwfs.yaml")


@pytest.mark.parametrize(
    "dotted, value, message",
    [
        ("control.gain", "fast", r"control\.gain = 'fast' is not a number"),
        ("control.gain", 7.0, r"control\.gain = 7\.0 is out of range; allowed 0 <= gain <= 2"),
        ("control.leak", float("nan"), r"control\.leak = nan is not finite"),
        ("loop.rate_hz", True, r"loop\.rate_hz = True is not a number"),
        ("control.nmodes", 2.5, r"control\.nmodes = 2\.5 is not an integer"),
        ("optics.detector.noise", "yes", r"optics\.detector\.noise = 'yes' is not a boolean"),
        ("optics.detector.dtype", "int8", r"optics\.detector\.dtype = 'int8' is not allowed; choose one of"),
        ("optics.detector.shape", [40], r"optics\.detector\.shape = \[40\] has 1 items; expected 2"),
        ("loop.name", "Bad Name", r"loop\.name = 'Bad Name' does not match"),
        ("control.svd_modes", 9, r"control\.svd_modes = 9 exceeds control\.nmodes = 5"),
    ],
)
def test_bad_value_is_refused_with_key_value_and_allowed(dotted, value, message):
    with pytest.raises(ConfigError, match=message):
        config.loads(_with(dotted, value), "x.yaml")


def test_a_transfer_file_that_does_not_exist_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"optics\.lantern\.transfer = .*no such file"):
        config.loads(_with("optics.lantern.transfer", str(tmp_path / "nope.npy")), "x.yaml")


def test_a_conf_file_that_does_not_exist_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml: no such conf file"):
        config.load(tmp_path / "nope.yaml")


def test_exponent_without_sign_gets_a_hint():
    text = DEFAULT.replace("flux_photons: 2.0e+5", "flux_photons: 2.0e5")
    with pytest.raises(ConfigError, match=r"write 2\.0e\+5"):
        config.loads(text, "x.yaml")


def test_section_hash_follows_the_optics_and_the_seed_only():
    a = config.loads(DEFAULT)
    b = config.loads(_with("control.gain", 0.1))
    c = config.loads(_with("optics.lantern.f_number", 6.0))
    d = config.loads(_with("loop.seed", 7))
    h = config.section_hash
    assert h(a, "optics") == h(b, "optics")
    assert h(a, "optics") != h(c, "optics")
    assert h(a, "optics") != h(d, "optics")


def test_a_duplicate_key_is_refused_with_both_line_numbers():
    text = DEFAULT.replace("  leak: 0.99", "  leak: 0.99\n  gain: 0.3")
    first = next(i for i, line in enumerate(DEFAULT.splitlines(), 1) if line.startswith("  gain:"))
    second = next(i for i, line in enumerate(text.splitlines(), 1) if line.startswith("  gain: 0.3"))
    with pytest.raises(ConfigError, match=rf"x\.yaml, line {second}: duplicate key 'control\.gain' \(first at line {first}\)"):
        config.loads(text, "x.yaml")


def test_a_duplicate_key_inside_a_list_entry_or_a_section_is_refused():
    text = DEFAULT.replace("{name: wfssig, mode: decimate, every: 50}", "{name: wfssig, mode: decimate, every: 50, every: 5}")
    with pytest.raises(ConfigError, match=r"duplicate key 'zenoh\.streams\[1\]\.every'"):
        config.loads(text, "x.yaml")
    text = DEFAULT + "\ncontrol:\n  gain: 0.1\n"
    with pytest.raises(ConfigError, match=r"duplicate key 'control' \(first at line \d+\)"):
        config.loads(text, "x.yaml")


@pytest.mark.parametrize("endpoint, message", [
    ("tcp/127.0.0.1:70000", r"port '70000' is not an integer in 1\.\.65535"),
    ("tcp/127.0.0.1:0", r"port '0' is not an integer in 1\.\.65535"),
    ("tcp/127.0.0.1", r"port .* is not an integer"),
    ("http/127.0.0.1:80", r"scheme 'http' is not one of tcp, tls, udp, quic"),
    ("tcp/256.1.1.1:7447", r"'256\.1\.1\.1' is not an IPv4 address"),
    ("tcp/[::zz]:7447", r"\[::zz\] is not an IPv6 address"),
    ("tcp/bad host:7447", r"host 'bad host' is not an IP address or a host name"),
    ("tcp/127.0.0.1:7447#iface=lo", r"endpoint options"),
    ("127.0.0.1:7447", r"expected PROTO/HOST:PORT"),
])
def test_a_bad_zenoh_endpoint_is_refused_naming_key_and_value(endpoint, message):
    with pytest.raises(ConfigError, match=r"line \d+: zenoh\.listen = .*" + message):
        config.loads(_with("zenoh.listen", endpoint), "x.yaml")
    with pytest.raises(ConfigError, match=r"zenoh\.connect\[1\] = .*" + message):
        config.loads(_with("zenoh.connect", ["tcp/127.0.0.1:7448", endpoint]), "x.yaml")


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/192.168.1.5:7448", "tcp/[::1]:7447",
                                      "udp/rtc-bench.example.org:7447", "quic/localhost:1"])
def test_good_zenoh_endpoints_load(endpoint):
    assert config.loads(_with("zenoh.listen", endpoint)).zenoh.listen == endpoint


@pytest.mark.parametrize("dotted", ["control.gain", "loop.rate_hz", "loop.seed", "optics.detector.flux_photons"])
def test_an_integer_too_large_is_a_clear_refusal_with_the_range_not_an_overflow(dotted):
    big = 10 ** 400
    key = re.escape(dotted)
    with pytest.raises(ConfigError, match=key + r" = 10+\.\.\.0+ \(401 characters\) is out of range; allowed"):
        config.loads(_with(dotted, big), "x.yaml")


def test_secure_conf_loads_with_access_control_on_and_roles():
    c = config.load(config.PROJECT_ROOT / "conf" / "secure.yaml")
    a = c.zenoh.access
    assert a.enabled and a.viewers == ("viewer",) and a.operators == ("operator",) and c.zenoh.insecure is False
    plain = config.load()
    assert plain.zenoh.access.enabled is False and plain.zenoh.tls.root_ca == ""
    # everything else is conf/plwfs.yaml's
    assert {k: v for k, v in c.to_dict().items() if k not in ("zenoh", "path")} == {
        k: v for k, v in plain.to_dict().items() if k not in ("zenoh", "path")}


def test_a_user_with_two_roles_or_roles_without_users_are_refused():
    data = yaml.safe_load(DEFAULT)
    data["zenoh"]["access"] = {"enabled": True, "users": "u", "viewers": ["ann"], "operators": ["ann"]}
    with pytest.raises(ConfigError, match=r"user 'ann' is both a viewer and an operator"):
        config.loads(yaml.safe_dump(data), "x.yaml")
    data["zenoh"]["access"] = {"enabled": True, "users": "u"}
    with pytest.raises(ConfigError, match=r"no user has a role"):
        config.loads(yaml.safe_dump(data), "x.yaml")


def test_a_number_too_long_for_python_to_parse_is_a_conf_error_with_its_line():
    text = DEFAULT.replace("  gain: 0.2 ", "  gain: 1" + "0" * 5000 + " ")
    line = next(i for i, l in enumerate(text.splitlines(), 1) if l.startswith("  gain: 1000"))
    with pytest.raises(ConfigError, match=rf"x\.yaml, line {line}: a number is too long"):
        config.loads(text, "x.yaml")


# ---- base: a conf that is another with some keys changed ----

SHIPPED = sorted(p.name for p in (config.PROJECT_ROOT / "conf").glob("*.yaml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_conf_loads_and_raw_is_what_it_loads(name):
    path = config.PROJECT_ROOT / "conf" / name
    c = config.load(path)
    data = config.raw(path)
    assert "base" not in data
    assert config.loads(yaml.safe_dump(data), name).to_dict() == {k: v for k, v in c.to_dict().items() if k != "path"}


def test_a_conf_on_a_base_is_the_base_with_its_keys_on_top():
    lwe, base = config.load(config.PROJECT_ROOT / "conf" / "lwe.yaml"), config.load()
    assert (lwe.control.basis, lwe.control.nmodes) == ("lwe", 12)
    assert lwe.loop.calib_dir == config.PROJECT_ROOT / "run" / "pl0" / "calib-lwe"
    # a mapping merges key by key: the rest of each section is the base's
    assert lwe.control.gain == base.control.gain and lwe.loop.name == base.loop.name
    strip = lambda c: {k: v for k, v in c.to_dict().items() if k not in ("path", "control", "loop")}  # noqa: E731
    assert strip(lwe) == strip(base)
    # a chain: cacao-hw is cacao (ImageStreamIO edges) without camsim
    hw = config.load(config.PROJECT_ROOT / "conf" / "cacao-hw.yaml")
    assert (hw.loop.name, hw.camera.simulate, hw.camera.source, hw.optics.detector.dtype) == ("cacaohw", False, "isio", "uint16")


def test_a_list_on_top_replaces_the_bases_list_whole(tmp_path):
    (tmp_path / "base.yaml").write_text(DEFAULT)
    top = tmp_path / "top.yaml"
    top.write_text("base: base.yaml\nzenoh:\n  streams:\n    - {name: wfssig, mode: decimate, every: 10}\n")
    c = config.load(top)
    assert [(s.name, s.every) for s in c.zenoh.streams] == [("wfssig", 10)]
    assert c.zenoh.listen == config.load().zenoh.listen  # the rest of the section is the base's


def test_a_bad_value_is_named_in_the_file_and_line_that_set_it(tmp_path):
    (tmp_path / "base.yaml").write_text(DEFAULT.replace("  leak: 0.99", "  leak: 1.5"))
    top = tmp_path / "top.yaml"
    top.write_text("# a comment\nbase: base.yaml\ncontrol:\n  gain: 0.3\n")
    leak_line = next(i for i, ln in enumerate(DEFAULT.splitlines(), 1) if ln.startswith("  leak:"))
    with pytest.raises(ConfigError, match=rf"base\.yaml, line {leak_line}: .*control\.leak"):
        config.load(top)
    (tmp_path / "base.yaml").write_text(DEFAULT)
    top.write_text("# a comment\nbase: base.yaml\ncontrol:\n  gain: -3\n  lek: 0.9\n")
    with pytest.raises(ConfigError, match=r"top\.yaml, line 5: unknown key 'control\.lek'"):
        config.load(top)
    top.write_text("base: base.yaml\ncontrol:\n  gain: -3\n")
    with pytest.raises(ConfigError, match=r"top\.yaml, line 3: .*control\.gain"):
        config.load(top)


@pytest.mark.parametrize("base,message", [
    ("nothere.yaml", r"line 1: base nothere\.yaml: no such conf file"),
    ("", r"line 1: base must name another conf file"),
    ("[a.yaml]", r"line 1: base must name another conf file"),
    ("a.yaml", r"b\.yaml, line 1: base a\.yaml: the bases go round in a circle "
               r"\(.*top\.yaml -> .*a\.yaml -> .*b\.yaml -> .*a\.yaml\)"),
    ("top.yaml", r"top\.yaml, line 1: base top\.yaml: the bases go round in a circle \(.*top\.yaml -> .*top\.yaml\)"),
])
def test_a_bad_base_is_refused_naming_it(tmp_path, base, message):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    top = tmp_path / "top.yaml"
    top.write_text(f"base: {base}\n")
    with pytest.raises(ConfigError, match=message):
        config.load(top)


def test_a_check_across_keys_names_the_one_the_top_file_set(tmp_path):
    (tmp_path / "base.yaml").write_text(DEFAULT)
    top = tmp_path / "top.yaml"
    top.write_text("base: base.yaml\ndisturb:\n  nmodes: 3\n")  # plwfs.yaml's disturb.modes = 7 is now too many
    with pytest.raises(ConfigError, match=r"top\.yaml, line 3: disturb\.modes = 7 exceeds disturb\.nmodes = 3"):
        config.load(top)
    top.write_text("base: base.yaml\noptics:\n  dm:\n    actuators: 20\n")
    with pytest.raises(ConfigError, match=r"top\.yaml, line 4: optics\.dm\.actuators_across_pupil = 45"):
        config.load(top)


def test_a_bad_list_item_is_named_where_its_list_was_written(tmp_path):
    (tmp_path / "base.yaml").write_text(_with("zenoh.connect", ["tcp/127.0.0.1:x"]))
    top = tmp_path / "top.yaml"
    top.write_text("base: base.yaml\nzenoh:\n  telemetry_hz: 5.0\n")
    line = next(i for i, ln in enumerate((tmp_path / "base.yaml").read_text().splitlines(), 1)
                if ln.strip().startswith("connect:"))
    with pytest.raises(ConfigError, match=rf"base\.yaml, line {line}: zenoh\.connect\[0\]"):
        config.load(top)


@pytest.mark.parametrize("text", ["", "[1, 2]\n"])
def test_a_base_that_is_not_a_conf_is_refused_naming_it(tmp_path, text):
    (tmp_path / "empty.yaml").write_text(text)
    top = tmp_path / "top.yaml"
    top.write_text("base: empty.yaml\ncontrol:\n  gain: 0.3\n")
    with pytest.raises(ConfigError, match=r"top\.yaml, line 1: base empty\.yaml: .*empty\.yaml is not a conf"):
        config.load(top)
