"""Parameter blocks in one process: declaration, validation, records, open/close."""

import itertools
import json
import math
import os

import numpy as np
import pytest

import rtc.params
from rtc.params import Param, ParamBlock, ParamError, StatusBlock, list_processes, remove_blocks

_count = itertools.count()

PARAMS = (
    Param("gain", 0.2, min=0.0, max=2.0, unit="", doc="leaky-integrator gain"),
    Param("leak", 0.99, min=0.0, max=1.0, doc="leak (1 = pure integrator)"),
    Param("loop", False, doc="loop closed (true) or open (false)"),
    Param("mode_gain", 1.0, min=0.0, max=10.0, size=12, doc="per-mode gain multiplier"),
    Param("nmodes", 12, min=1, max=19, readonly=True, doc="controlled modes"),
    Param("zero", False, doc="write true to zero the integrator"),
    Param("stroke", 1.0, min=0.0, unit="um", doc="largest |surface| sent to the DM"),
)


@pytest.fixture
def loop():
    name = f"tp{os.getpid()}x{next(_count)}"
    yield name
    remove_blocks(name)
    assert not [e for e in os.listdir("/dev/shm") if e.startswith(name + ".")], "blocks left behind"


@pytest.fixture
def block(loop):
    pb = ParamBlock.create(loop, "ctrl", PARAMS)
    yield pb
    pb.close()


def test_public_surface_is_small_and_stable():
    assert sorted(rtc.params.__all__) == sorted(
        ["Param", "ParamBlock", "StatusBlock", "ParamError", "STATES", "list_processes", "remove_blocks"])


def test_another_opener_sees_the_schema_and_defaults(block, loop):
    other = ParamBlock.open(loop, "ctrl")
    assert other.params == block.params
    v = other.values()
    assert (v.gain, v.leak, v.loop, v.nmodes, v.zero) == (0.2, 0.99, False, 12, False)
    assert isinstance(v.nmodes, int) and isinstance(v.loop, bool)
    np.testing.assert_array_equal(v.mode_gain, np.ones(12))
    other.close()


def test_a_set_is_seen_by_another_opener_and_bumps_the_version(block, loop):
    other = ParamBlock.open(loop, "ctrl")
    v0 = block.version
    assert other.set("gain", 0.5) == 0.5
    assert block.version == v0 + 1
    assert block.get("gain") == 0.5
    other.close()


@pytest.mark.parametrize("name,value,applied", [
    ("gain", 1, 1.0),
    ("gain", np.float32(0.25), 0.25),
    ("loop", True, True),
    ("loop", 1, True),
    ("loop", np.bool_(False), False),
    ("mode_gain", 3.0, [3.0] * 12),
    ("mode_gain", [i / 2 for i in range(12)], [i / 2 for i in range(12)]),
    ("mode_gain", np.arange(10, dtype=np.int32).tolist() + [0, 1], list(range(10)) + [0, 1]),
    ("mode_gain", np.arange(12, dtype=np.float32) / 2, [i / 2 for i in range(12)]),
    ("stroke", 1e6, 1e6),
])
def test_good_sets_are_applied_as_typed_values(block, name, value, applied):
    out = block.set(name, value)
    got = block.get(name)
    if isinstance(applied, list):
        np.testing.assert_array_equal(got, applied)
        np.testing.assert_array_equal(out, applied)
    else:
        assert got == applied and type(got) is type(applied)


def test_an_integral_float_sets_an_int_but_a_fraction_does_not(block):
    assert block.set_internal("nmodes", 7.0) == 7
    assert type(block.get("nmodes")) is int
    with pytest.raises(ParamError, match="not an integer"):
        block.set_internal("nmodes", 7.5)


@pytest.mark.parametrize("name,value,expect", [
    ("nope", 1.0, "no parameter 'nope'"),
    ("nmodes", 5, "read-only"),
    ("gain", math.nan, r"gain = nan .*not finite"),
    ("gain", math.inf, r"gain = inf .*not finite"),
    ("gain", -math.inf, r"gain = -inf .*not finite"),
    ("gain", "0.3", r"gain = '0.3' .*string"),
    ("gain", 2.5, r"gain = 2.5 .*\[0.0, 2.0\].*out of range"),
    ("gain", -0.1, r"gain = -0.1 .*out of range"),
    ("gain", True, r"gain = True .*bool"),
    ("gain", None, r"gain = None refused"),
    ("gain", [0.1], r"not a sequence"),
    ("loop", 2, r"loop = 2 .*bool"),
    ("loop", "true", r"loop = 'true' .*string"),
    ("loop", 0.0, r"loop = 0.0 .*bool"),
    ("mode_gain", [1.0] * 11, r"mode_gain = .*12 values.*got 11 values"),
    ("mode_gain", [[1.0] * 12], r"got shape \(1, 12\)"),
    ("mode_gain", [1.0] * 11 + [math.nan], r"mode_gain\[11\] = nan .*not finite"),
    ("mode_gain", [1.0] * 11 + [11.0], r"mode_gain\[11\] = 11.0 .*out of range"),
    ("mode_gain", np.full(12, 20.0), r"mode_gain\[0\] = 20.0 .*out of range"),
    ("mode_gain", [1.0] * 11 + ["x"], r"mode_gain\[11\] = 'x' .*string"),
    ("mode_gain", -1.0, r"mode_gain = -1.0 .*out of range"),
    ("stroke", -1.0, r"stroke = -1.0 .*\[0.0, inf\]"),
])
def test_bad_sets_raise_a_param_error_naming_the_thing_and_change_nothing(block, loop, name, value, expect):
    before_version, before = block.version, block.records()
    with pytest.raises(ParamError, match=expect) as err:
        block.set(name, value)
    assert f"{loop}.ctrl" in str(err.value)
    assert block.version == before_version
    assert block.records() == before


def test_set_internal_writes_read_only_params_but_still_validates(block):
    assert block.set_internal("nmodes", 5) == 5
    assert block.get("nmodes") == 5
    with pytest.raises(ParamError, match=r"nmodes = 20 .*\[1, 19\]"):
        block.set_internal("nmodes", 20)
    assert block.get("nmodes") == 5


def test_values_returns_copies_that_do_not_alias_the_block(block):
    v = block.values()
    v.mode_gain[:] = 7.0
    np.testing.assert_array_equal(block.get("mode_gain"), np.ones(12))
    version, v2 = block.read()
    assert version == block.version and v2.gain == 0.2


def test_records_are_json_ready_and_complete(block):
    rec = block.record("mode_gain")
    assert set(rec) == {"name", "value", "min", "max", "doc", "unit", "type", "readonly", "size"}
    assert rec["value"] == [1.0] * 12 and rec["size"] == 12 and rec["type"] == "float"
    assert block.record("nmodes")["readonly"] is True
    assert block.record("stroke")["max"] is None and block.record("stroke")["unit"] == "um"
    text = json.dumps(block.records(), allow_nan=False)
    assert [r["name"] for r in json.loads(text)] == [p.name for p in PARAMS]


def test_initial_values_override_defaults_and_are_validated(loop):
    pb = ParamBlock.create(loop, "ctrl", PARAMS, initial={"gain": 0.03, "mode_gain": 2})
    assert pb.get("gain") == 0.03
    np.testing.assert_array_equal(pb.get("mode_gain"), np.full(12, 2.0))
    pb.close()
    with pytest.raises(ParamError, match=rf"{loop}.ctrl2.leak = 1.5 "):
        ParamBlock.create(loop, "ctrl2", PARAMS, initial={"leak": 1.5})
    with pytest.raises(ParamError, match="unknown parameter.*gian"):
        ParamBlock.create(loop, "ctrl2", PARAMS, initial={"gian": 0.1})
    assert list_processes(loop) == ["ctrl"]


@pytest.mark.parametrize("kwargs,expect", [
    (dict(name="g", default=3.0, min=0.0, max=2.0), "out of range"),
    (dict(name="g", default=1.0, min=2.0, max=0.0), "min 2.0 > max 0.0"),
    (dict(name="g", default=True, min=0.0), "bool takes no min/max"),
    (dict(name="g", default="x"), "not a bool, int or float"),
    (dict(name="2g", default=1.0), "not an identifier"),
    (dict(name="g", default=[1.0, 2.0]), "needs size="),
    (dict(name="g", default=1.0, size=0), "size 0"),
    (dict(name="g", default=1.0, max=math.inf), "finite number or None"),
])
def test_bad_declarations_are_refused(kwargs, expect):
    with pytest.raises(ParamError, match=expect):
        Param(**kwargs)


def test_a_parameter_declared_twice_is_refused(loop):
    with pytest.raises(ParamError, match="declared twice: gain"):
        ParamBlock.create(loop, "ctrl", PARAMS + (Param("gain", 0.1),))


def test_opening_a_missing_block_names_the_loop_and_the_running_processes(block, loop):
    st = StatusBlock.create(loop, "mvm")
    with pytest.raises(ParamError, match=rf"no process 'wfsproc' in loop '{loop}' \(running: ctrl, mvm"):
        ParamBlock.open(loop, "wfsproc")
    with pytest.raises(ParamError, match=r"running: none"):
        ParamBlock.open(loop + "z", "ctrl")
    st.close()


def test_names_that_cannot_be_file_names_are_refused():
    with pytest.raises(ParamError, match="process name 'a.b' is invalid"):
        ParamBlock.open("pl0", "a.b")


def test_recreating_replaces_the_block_and_old_openers_notice(block, loop):
    other = ParamBlock.open(loop, "ctrl")
    assert other.is_current()
    block.close()
    new = ParamBlock.create(loop, "ctrl", PARAMS, initial={"gain": 1.5})
    assert not other.is_current() and new.is_current()
    assert ParamBlock.open(loop, "ctrl").get("gain") == 1.5
    other.unlink()  # not its block any more: must not remove the new one
    assert list_processes(loop) == ["ctrl"]
    new.close()


def test_remove_blocks_removes_only_the_named_process(loop):
    a = ParamBlock.create(loop, "a", PARAMS)
    b = StatusBlock.create(loop, "b")
    removed = remove_blocks(loop, "a")
    assert removed == [f"/dev/shm/{loop}.a.params"]
    assert list_processes(loop) == ["b"]
    a.close()
    b.close()


def test_numpy_typed_declarations_survive_the_json_schema(loop):
    table = (Param("g", np.float32(0.5), min=np.float32(0.0), max=np.float64(1.0)),
             Param("n", np.int64(3), min=np.int32(1), max=np.int64(9)),
             Param("v", np.array([0.5, 0.25], np.float32), min=0.0, max=1.0, size=2),
             Param("b", np.bool_(True)))
    pb = ParamBlock.create(loop, "x", table)
    other = ParamBlock.open(loop, "x")
    assert [p.type for p in other.params] == ["float", "int", "float", "bool"]
    assert other.get("n") == 3 and other.get("b") is True
    np.testing.assert_array_equal(other.get("v"), [0.5, 0.25])
    json.dumps(other.records(), allow_nan=False)
    pb.close()
    other.close()
