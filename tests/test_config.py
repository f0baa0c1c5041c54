"""The conf loader: the default conf loads, and every kind of bad file stops with one clear line."""

from pathlib import Path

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
