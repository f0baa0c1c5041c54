"""CPU pinning of the real-time processes (conf loop.camsim_cpus, loop.chain_cpus)."""

import os

import pytest
import yaml
from looptools import make_conf, running_loop

from rtc import config
from rtc.errors import ConfigError
from rtc.runtime import runctl

CPUS = sorted(os.sched_getaffinity(0))


def _conf_file(tmp_path, **loop):
    conf = make_conf(tmp_path)
    data = config.raw(conf.path)
    data["loop"].update(loop)
    path = tmp_path / "cpus.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_cpu_the_machine_does_not_have_is_refused_naming_the_key_and_the_cpus_there(tmp_path):
    missing = config.online_cpus()[-1] + 1
    path = _conf_file(tmp_path, camsim_cpus=[missing])
    with pytest.raises(ConfigError) as exc:
        config.load(path)
    msg = str(exc.value)
    assert "loop.camsim_cpus" in msg and f"CPU {missing}" in msg and "not online" in msg


def test_a_negative_cpu_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="chain_cpus"):
        config.load(_conf_file(tmp_path, chain_cpus=[-1]))


def test_no_cpus_named_means_no_pinning(tmp_path):
    conf = make_conf(tmp_path)
    assert conf.loop.camsim_cpus == () and conf.loop.chain_cpus == ()


@pytest.mark.multiproc
@pytest.mark.timeout(300)
@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs")
def test_camsim_and_the_chain_run_on_the_cpus_the_conf_names(tmp_path):
    conf = config.load(_conf_file(tmp_path, camsim_cpus=[CPUS[0]], chain_cpus=[CPUS[1]]))
    with running_loop(tmp_path, conf=conf) as conf:
        pids = runctl.loop_pids(conf)
        assert os.sched_getaffinity(pids["camsim"]) == {CPUS[0]}
        for proc in ("wfsproc", "mvm", "ctrl", "dmcomb"):
            assert os.sched_getaffinity(pids[proc]) == {CPUS[1]}, proc
