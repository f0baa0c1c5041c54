"""Parameter and status blocks shared between real processes."""

import itertools
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rtc.params import Param, ParamBlock, ParamError, StatusBlock, remove_blocks

pytestmark = [pytest.mark.multiproc, pytest.mark.timeout(60)]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 512  # a vector long enough that an unprotected copy would often be torn
_count = itertools.count()
VEC = (Param("v", 0.0, min=0.0, max=1e9, size=N, doc="test vector"), Param("x", 0.0, doc="scalar"))


@pytest.fixture
def loop():
    name = f"tm{os.getpid()}x{next(_count)}"
    yield name
    remove_blocks(name)
    assert not [e for e in os.listdir("/dev/shm") if e.startswith(name + ".")], "blocks left behind"


@pytest.fixture
def spawn():
    """Start ``python -c CODE`` children; kill and reap them all at teardown."""
    children = []

    def start(code: str, *args: str) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        children.append(p)
        return p

    yield start
    for p in children:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=10)


WRITER = """
    import sys
    from rtc.params import ParamBlock
    pb = ParamBlock.open(sys.argv[1], "ctrl")
    base, count = int(sys.argv[2]), int(sys.argv[3])
    for k in range(count):
        pb.set("v", float(base + k))
    print("done", flush=True)
"""


def read_until(pb, child_procs, final_values):
    """Read the vector until every writer exited; return the set of values seen (checking each read)."""
    seen = set()
    while True:
        finished = all(p.poll() is not None for p in child_procs)
        v = pb.get("v")
        assert np.all(v == v[0]), f"torn vector: {np.unique(v)[:5]}"
        seen.add(float(v[0]))
        if finished:
            return seen


def test_a_vector_written_by_another_process_is_never_read_torn(loop, spawn):
    pb = ParamBlock.create(loop, "ctrl", VEC)
    child = spawn(WRITER, loop, "1", "3000")
    seen = read_until(pb, [child], {3000.0})
    assert child.wait(timeout=30) == 0, child.stderr.read()
    assert max(seen) == 3000.0
    assert pb.version == 3000
    pb.close()


def test_two_writer_processes_never_interleave_and_lose_no_version(loop, spawn):
    pb = ParamBlock.create(loop, "ctrl", VEC)
    a = spawn(WRITER, loop, "1", "2000")
    b = spawn(WRITER, loop, "100000", "2000")
    read_until(pb, [a, b], None)
    assert a.wait(timeout=30) == 0 and b.wait(timeout=30) == 0, a.stderr.read() + b.stderr.read()
    # every set incremented the version under the lock: none lost to a race
    assert pb.version == 4000
    assert pb.get("v")[0] in (2000.0, 100000.0 + 1999)
    pb.close()


@pytest.mark.parametrize("reap", [True, False], ids=["reaped", "zombie"])
def test_status_of_a_child_killed_with_sigkill_shows_it_not_alive(loop, spawn, reap):
    child = spawn("""
        import sys, time
        from rtc.params import StatusBlock
        st = StatusBlock.create(sys.argv[1], "camsim")
        st.set_state("running")
        for _ in range(10):
            st.tick(1000)
        print("ready", flush=True)
        time.sleep(60)
    """, loop)
    assert child.stdout.readline().strip() == "ready"
    st = StatusBlock.open(loop, "camsim")
    snap = st.snapshot()
    assert snap["alive"] is True and snap["pid"] == child.pid and snap["loop_count"] == 10
    os.kill(child.pid, signal.SIGKILL)
    if reap:
        child.wait(timeout=10)
    else:  # not reaped: a zombie must still count as dead
        deadline = time.monotonic() + 10
        while not _is_zombie(child.pid) and time.monotonic() < deadline:
            time.sleep(0.01)
    snap = st.snapshot()
    assert snap["alive"] is False
    assert snap["state"] == "running" and snap["loop_count"] == 10
    st.close()


def _is_zombie(pid: int) -> bool:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] == "Z"


def test_a_block_owned_by_a_live_process_is_not_replaced_but_a_dead_ones_is(loop, spawn):
    child = spawn("""
        import sys, time
        from rtc.params import ParamBlock, Param
        pb = ParamBlock.create(sys.argv[1], "ctrl", (Param("x", 1.0),))
        print("ready", flush=True)
        time.sleep(60)
    """, loop)
    assert child.stdout.readline().strip() == "ready"
    with pytest.raises(ParamError, match=rf"belongs to live pid {child.pid}"):
        ParamBlock.create(loop, "ctrl", VEC)
    assert ParamBlock.open(loop, "ctrl").get("x") == 1.0
    child.kill()
    child.wait(timeout=10)
    pb = ParamBlock.create(loop, "ctrl", VEC)
    assert ParamBlock.open(loop, "ctrl").names == ["v", "x"]
    pb.close()


def test_a_writer_killed_in_the_middle_of_a_set_blocks_no_one(loop, spawn):
    pb = ParamBlock.create(loop, "ctrl", VEC)
    child = spawn("""
        import sys, os
        from rtc.params import ParamBlock
        pb = ParamBlock.open(sys.argv[1], "ctrl")
        lock = pb._locked()
        lock.__enter__()
        pb._hdr[5] += 1          # seq odd: write in progress
        pb._vals[:10] = 7.0      # half a vector
        os._exit(0)              # dies holding the lock, mid-write
    """, loop)
    assert child.wait(timeout=30) == 0, child.stderr.read()
    v0 = pb.version
    assert pb.get("x") == 0.0  # a reader falls back to the (freed) lock and repairs the seqlock
    assert pb.version == v0 + 1  # the repair marks the block changed, so the owner re-reads it
    assert pb.set("v", 3.0)[0] == 3.0
    np.testing.assert_array_equal(ParamBlock.open(loop, "ctrl").get("v"), np.full(N, 3.0))
    pb.close()
