"""README.md and docs/*.md name only what exists: every repository path, module, `rtc` subcommand
and option, Python name and conf key they put in backticks.

A span in backticks (outside fenced blocks) is checked by what it looks like:

- a path under one of the repository's folders (``rtc/fast/driver.py``, ``tests/test_x.py::test_y``,
  ``rtc/exp/NAME.py`` with NAME any file), or a bare ``name.py`` / ``name.sh`` file name: it exists;
- ``python -m X ...``: module X exists, and each ``--option`` after it is one the sources spell;
- ``rtc A B ... --opt``: each word is a subcommand of `rtc.cli.build_parser`'s parser (``a/b``
  and ``a|b`` are alternatives) and each option one its parser takes;
- ``scripts/X.sh ... --opt`` or a lone ``--opt``: the option is one the sources spell;
- ``rtc.x.y``, ``streams.x``, ``processes.x``, ``bench.x``: an importable module, then attributes;
- ``section.key`` (``loop.rate_hz``, ``optics.lantern.*``, ``conf.loop.name``, ``zenoh.tls: ...``)
  whose first word is a conf section: the schema (`rtc.config.SCHEMA`) has it; ``proc.param``
  whose first word is a process: the process has that parameter.

The same holds for the command lines of fenced blocks. Anything else is prose and is not read.
Placeholders (all-capitals words such as NAME, CONF, ``{loop}``) stand for any value.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
from functools import cache
from pathlib import Path

import pytest

from rtc import config
from rtc.cli import build_parser
from rtc.telemetry import fields

ROOT = config.PROJECT_ROOT
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FOLDERS = ("bench", "conf", "docs", "processes", "rtc", "scripts", "streams", "tests")
PACKAGES = ("rtc", "streams", "processes", "bench")
SOURCES = ("bench", "processes", "rtc", "scripts", "streams", "tests")
FILE_EXT = re.compile(r"\.(py|sh|yaml|c|toml)$")
OUTPUT_EXT = re.compile(r"\.(md|json|html|npy|npz|fits|png|txt|log|h)$")  # a page, an output, a peer's header
PLACEHOLDER = re.compile(r"^[A-Z][A-Z_]+$")  # NAME, CONF, PROC, KEY ...
ZENOH_KEY = re.compile(r"^rtc/(\{loop\}|pl\d*|\*)")  # rtc/pl0/ctrl/param/gain: a zenoh key, not a path
COMMAND = re.compile(r"^(scripts/|python -m |rtc )")  # a command line of a fenced block


def spans(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of every inline span in backticks, and of every command line in a fenced
    block (``scripts/...``, ``python -m ...``, ``rtc ...``; its comment, a ``$ `` prompt and
    ``VAR=value`` prefixes left out; ``.venv/bin/python`` read as ``python``)."""
    out, fenced = [], False
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            out += [(n, m) for m in re.findall(r"`([^`\n]+)`", line)]
            continue
        cmd = re.sub(r"^(\$ |[A-Z_]+=\S+ )+", "", line.split(" #")[0].strip()).replace(".venv/bin/python", "python")
        if COMMAND.match(cmd) and not re.match(r"^rtc \S+:", cmd):  # "rtc calib: ..." is an error it printed
            out.append((n, cmd.rstrip(" \\")))
    return out


# ----------------------------------------------------------------------------- what exists
@cache
def source_text() -> str:
    """Every source file of the project, to look an option's spelling up in."""
    return "\n".join(p.read_text(errors="replace") for d in SOURCES for p in sorted((ROOT / d).rglob("*"))
                     if p.suffix in (".py", ".sh") and ".venv" not in p.parts and p != Path(__file__))


@cache
def basenames() -> set[str]:
    return {p.name for d in FOLDERS for p in (ROOT / d).rglob("*") if ".venv" not in p.parts} | {
        p.name for p in ROOT.iterdir()}


@cache
def process_params(proc: str) -> set[str] | None:
    """The names a page may write as ``proc.NAME``: processes.PROC's parameters and the telemetry
    fields it publishes (`rtc.telemetry.fields`, which alarm rules name); None if there is no such process."""
    if importlib.util.find_spec(f"processes.{proc}") is None:
        return None
    mod = importlib.import_module(f"processes.{proc}")
    params = mod.PARAMS if hasattr(mod, "PARAMS") else mod.make_params(config.load())
    return {p.name for p in params} | set(fields.fields_of(proc))


def path_exists(text: str) -> bool:
    path, _, test = text.partition("::")
    pattern = "/".join("*" if PLACEHOLDER.match(Path(part).stem) else part for part in path.rstrip("/").split("/"))
    hits = list(ROOT.glob(pattern))
    if not hits:
        return False
    if test:  # tests/test_x.py::test_name (a trailing ... or [param] is a shorthand)
        name = re.split(r"\.\.\.|\[", test)[0]
        return any(re.search(rf"def {re.escape(name)}", h.read_text()) for h in hits)
    return True


def python_name_exists(dotted: str) -> bool:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        mod = ".".join(parts[:k])
        try:
            if importlib.util.find_spec(mod) is None:
                continue
        except ModuleNotFoundError:
            continue
        obj = importlib.import_module(mod)
        for attr in parts[k:]:
            if PLACEHOLDER.match(attr):
                return True
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def conf_key_exists(dotted: str) -> bool:
    """The schema has this key or section (a trailing ``*`` or ``.`` names a section's keys)."""
    node = config.SCHEMA
    for part in dotted.rstrip(".").split("."):
        if part == "*" and isinstance(node, dict):
            return True
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _subparsers(parser: argparse.ArgumentParser) -> dict | None:
    """Subcommand name -> its parser, or None for a parser without subcommands."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return None


def _options(parser) -> set[str]:
    """The options `parser` takes; a parser of subcommands also those of its subcommands
    (``rtc --connect`` names the option every command that reaches the loop takes)."""
    own = {o for action in parser._actions for o in action.option_strings}
    return own.union(*(_options(p) for p in (_subparsers(parser) or {}).values()))


def rtc_command_problem(words: list[str]) -> str | None:
    """What in ``rtc WORDS`` the CLI does not have, or None."""
    parser = build_parser()
    for word in words:
        word = word.strip("[]")
        if word.startswith("-"):
            opt = word.split("=")[0]
            if not _options(parser):  # rtc exp NAME hands its arguments to the experiment's own parser
                if options_spelled([opt]):
                    return f"option {opt} (no source spells it)"
            elif opt not in _options(parser):
                return f"option {opt} (this parser has {sorted(_options(parser))})"
            continue
        choices = _subparsers(parser)
        if choices is None:
            continue  # an argument
        if PLACEHOLDER.match(word):
            return None  # rtc exp NAME ...: any of them, whose options are not known here
        alts = [w for w in re.split(r"\\?\||/", word) if w]
        missing = [w for w in alts if w not in choices]
        if missing:
            return f"subcommand {missing[0]} (known: {', '.join(choices)})"
        parser = choices[alts[0]]
    return None


def options_spelled(words: list[str]) -> str | None:
    """The first ``--option`` in `words` that no source file spells, or None."""
    for word in words:
        opt = word.strip("[]").split("=")[0]
        if opt.startswith("--") and len(opt) > 2 and not re.search(rf"{re.escape(opt)}\b", source_text()):
            return opt
    return None


# ----------------------------------------------------------------------------- one span
def problem(text: str) -> str | None:
    """Why the span names something that does not exist, or None (it exists, or it is prose)."""
    text = text.strip()
    words = text.split()
    if not words or "{" in words[0] or "<" in words[0]:
        return None
    head = words[0]
    if words[:2] == ["python", "-m"] and len(words) > 2:
        mod = words[2]
        if PLACEHOLDER.match(mod.rsplit(".", 1)[-1]):
            return None
        if importlib.util.find_spec(mod) is None:
            return f"no module {mod}"
        opt = options_spelled(words[3:])
        return f"no source spells option {opt}" if opt else None
    if head == "rtc" and len(words) > 1:
        missing = rtc_command_problem(words[1:])
        return f"rtc has no {missing}" if missing else None
    if "/" in head and head.split("/")[0] in FOLDERS and not ZENOH_KEY.match(head):
        stem, dot, attr = head.rpartition(".")
        if dot and "/" not in attr and not FILE_EXT.search(head) and not OUTPUT_EXT.search(head) and "::" not in head:
            # tests/looptools.make_conf: a name defined in a module given by its path
            if not path_exists(stem + ".py"):
                return f"no file {stem}.py"
            return None if re.search(rf"\b{re.escape(attr)}\b", (ROOT / f"{stem}.py").read_text()) else \
                f"{stem}.py defines no {attr}"
        if not path_exists(head):
            return f"no test {head}" if "::" in head else f"no file {head}"
        opt = options_spelled(words[1:]) if head.endswith(".sh") else None
        return f"no source spells option {opt}" if opt else None
    if "/" not in head and FILE_EXT.search(head) and not PLACEHOLDER.match(head.split(".")[0]):
        return None if head in basenames() else f"no file named {head}"
    if OUTPUT_EXT.search(head):
        return None
    name = re.split(r"[(\[ :]", text)[0].removeprefix("conf.")
    if not re.fullmatch(r"[A-Za-z_][\w]*(\.[\w*]+)+\.?", name):
        return None
    first = name.split(".")[0]
    if first in PACKAGES:
        return None if python_name_exists(name) else f"no Python name {name}"
    if first in config.SCHEMA and re.match(rf"{re.escape(name)}\(", text):  # optics.spot_masks(conf): a call
        return None if python_name_exists("rtc." + name) else f"no Python name rtc.{name}"
    if first in config.SCHEMA:
        if conf_key_exists(name):
            return None
        params = process_params(first)  # logger.record: the logger's parameter, not a conf key
        if params is not None and name.count(".") == 1 and name.split(".")[1] in params:
            return None
        return f"the conf schema has no key {name}"
    params = process_params(first)
    if params is not None and name.count(".") == 1:
        return None if name.split(".")[1] in params else f"process {first} has no parameter {name.split('.')[1]} (nor telemetry field)"
    return None


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_name_a_page_puts_in_backticks_exists(doc):
    stale = [f"{doc.relative_to(ROOT)}:{n}: `{text}`: {why}"
             for n, text in spans(doc) if (why := problem(text)) is not None]
    assert not stale, "names of things that do not exist:\n" + "\n".join(stale)


@pytest.mark.parametrize("text, why", [
    ("rtc/fast/nosuchfile.py", "no file"),
    ("tests/test_logger.py::test_no_such_test", "no test"),
    ("python -m rtc.nosuchmodule", "no module"),
    ("python -m bench.bench_restart --no-such-option", "option --no-such-option"),
    ("rtc calib nosuchstep", "subcommand nosuchstep"),
    ("rtc exp static --no-such-option", "option --no-such-option"),
    ("scripts/bench.sh --no-such-option", "option --no-such-option"),
    ("rtc.optics.kernel.no_such_function", "no Python name"),
    ("loop.no_such_key", "no key loop.no_such_key"),
    ("loop.no_such_key: true", "no key loop.no_such_key"),
    ("conf.optics.lantern.no_such_key", "no key optics.lantern.no_such_key"),
    ("ctrl.no_such_param", "no parameter no_such_param"),
    ("nosuchfile.py", "no file named"),
])
def test_a_stale_name_is_caught_for_what_it_names(text, why):
    got = problem(text)
    assert got is not None and why in got, got


def test_the_command_lines_of_a_fenced_block_are_read_too(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("prose `loop.rate_hz`\n```bash\n$ .venv/bin/python -m rtc.nosuchmodule --conf X   # a comment\n"
                    "rtc calib: an error it printed\nscripts/bench.sh CONF --seconds 20 \\\n    --no-search\n```\n")
    assert spans(page) == [(1, "loop.rate_hz"), (3, "python -m rtc.nosuchmodule --conf X"),
                           (5, "scripts/bench.sh CONF --seconds 20")]
    assert [problem(t) for _, t in spans(page)] == [None, "no module rtc.nosuchmodule", None]


@pytest.mark.parametrize("text", [
    "rtc/fast/driver.py", "rtc/exp/NAME.py", "tests/test_isio*.py", "tests/test_logger.py::test_gaps_are_counted...",
    "python -m streams list", "python -m processes.NAME --conf FILE", "rtc calib dark/ref/rm/cm/all",
    "rtc exp static\\|lwe --conf CONF", "rtc.config.load", "loop.rate_hz", "optics.lantern.*", "conf.zenoh.listen",
    "logger.record", "ctrl.gain", "rtc/pl0/ctrl/param/gain", "{run_dir}/logs/supervise.log", "the loop", "camsim.py",
])
def test_names_that_exist_and_prose_pass(text):
    assert problem(text) is None
