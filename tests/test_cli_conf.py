"""``rtc conf``: a conf as loaded, every key with its value and the file and line that set it."""

import json

from rtc import config
from rtc.cli import main

CONF = config.PROJECT_ROOT / "conf"


def _line(path, startswith: str) -> int:
    return next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if ln.startswith(startswith))


def test_each_value_names_the_file_and_line_that_set_it_or_default(capsys):
    assert main(["conf", "control.nmodes", "control.gain", "control.law", "--conf", str(CONF / "lwe.yaml")]) == 0
    out = dict(line.split(" = ", 1) for line in capsys.readouterr().out.splitlines())
    assert out["control.nmodes"].split()[0] == "12"
    assert out["control.nmodes"].endswith(f"conf/lwe.yaml, line {_line(CONF / 'lwe.yaml', '  nmodes:')}")
    assert out["control.gain"].endswith(f"conf/plwfs.yaml, line {_line(CONF / 'plwfs.yaml', '  gain:')}")
    assert out["control.law"].split() == ['"integrator"', "default"]  # no file sets it: the schema's default


def test_a_chain_of_bases_and_json(capsys):
    assert main(["conf", "loop", "camera.simulate", "--json", "--conf", str(CONF / "cacao-hw.yaml")]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["camera.simulate"]["value"] is False  # the top file as it was named: here an absolute path
    assert got["camera.simulate"]["from"].endswith(f"conf/cacao-hw.yaml, line {_line(CONF / 'cacao-hw.yaml', '  simulate:')}")
    assert got["loop.rate_hz"]["from"].startswith("conf/plwfs.yaml, line ")  # through cacao.yaml to plwfs.yaml
    assert got["loop.name"]["value"] == "cacaohw" and set(got) - {"camera.simulate"} == {k for k in got if k.startswith("loop.")}


def test_an_unknown_key_is_refused_in_one_line_with_a_suggestion(capsys):
    assert main(["conf", "contrl"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no key 'contrl'" in err and "did you mean 'control'" in err
