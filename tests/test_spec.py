"""docs/spec.md, the project's statement of its contracts, against its readers and the code.

Every "SPEC section N" (or "SPEC N", "SPEC section N.M", "SPEC section N/M") in the code,
the tests and the docs must name a section heading of docs/spec.md, and the spec must list
what the code defines: every verb and option of ``ulaop``, every frame kind and its header
keys, the codec's rejection reasons, the keys, the ``/viz`` topics, the control commands,
every event code at its level and every node state (the members of their enums, both
ways: nothing listed that the code does not define).
"""

from __future__ import annotations

import argparse
import ast
import re
from pathlib import Path

import pytest

from acquisition.cli import build_parser
from acquisition.nodes.control import COMMANDS
from acquisition.runtime.vocabulary import EventCode, NodeState
from recordings import frame, tables, topics
from recordings.viz import VIZ_TOPICS
from recordings.vocabulary import FrameKind

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "docs" / "spec.md"
CITING_DIRS = ("acquisition", "drivers", "processing", "recordings", "tests", "docs")
CITING_FILES = ("README.md",)
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".rst", ".cfg", ".ini"}

# The first statement's section numbers, which existing citations rely on.
FIRST_SECTIONS = {
    "1": "units and frames of reference",
    "2": "probe and elements",
    "3": "transmit and echo timing",
    "4": "the frame",
    "5": "keys and topics",
    "6": "mcap recordings",
    "7": "session config",
    "8": "command line",
}

# Between "SPEC", "section" and the number: spaces, a line break, and the comment or
# quote markers a wrapped line starts with ("SPEC section\n    # 3", "SPEC\n> section 4").
_GAP = r"(?:\s|#|//|\*|>)+"
_NUMBER = r"\d+(?:\.\d+)?"
CITATION = re.compile(rf"\bSPEC(?:'s)?{_GAP}(?:sections?{_GAP})?({_NUMBER}(?:\s*(?:/|\band\b)\s*{_NUMBER})*)(?![\d.]*\d)")
HEADING = re.compile(r"^## (\d+)\. (.+?)\s*$", re.M)
SUBHEADING = re.compile(r"^### (\d+\.\d+) (.+?)\s*$", re.M)


def _citations(text: str) -> list[tuple[int, str]]:
    """(line of "SPEC", section) of every numbered SPEC citation in ``text``."""
    out = []
    for m in CITATION.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        out.extend((line, n) for n in re.split(r"\s*(?:/|\band\b)\s*", m.group(1)))
    return out


def _citing_files() -> list[Path]:
    files = [ROOT / f for f in CITING_FILES]
    for d in CITING_DIRS:
        files += [p for p in sorted((ROOT / d).rglob("*")) if p.is_file() and p.suffix in TEXT_SUFFIXES and "__pycache__" not in p.parts]
    return files


@pytest.fixture(scope="module")
def spec() -> str:
    assert SPEC.is_file(), f"{SPEC} is missing: the project's contracts"
    return SPEC.read_text(encoding="utf-8")


def _sections(text: str) -> dict[str, str]:
    return {m.group(1): m.group(2) for m in HEADING.finditer(text)}


def _subsections(text: str) -> dict[str, str]:
    return {m.group(1): m.group(2) for m in SUBHEADING.finditer(text)}


def _body(text: str, number: str) -> str:
    """The text of section (or subsection) ``number``, up to the next heading of its level or above."""
    level = "###" if "." in number else "##"
    start = re.search(rf"^{level} {re.escape(number)}[. ]", text, re.M)
    assert start is not None, f"docs/spec.md has no heading {level} {number}"
    stop = re.compile(r"^#{2,3} " if level == "###" else r"^## ", re.M).search(text, start.end())
    return text[start.end() : stop.start() if stop else len(text)]


# ------------------------------------------------------------------ citations resolve
def test_citation_pattern():
    """The scanner finds the citation forms in use, and no false ones."""
    s = "SPEC"
    assert _citations(f"({s} section 4)") == [(1, "4")]
    assert _citations(f"{s} section 8's frame files") == [(1, "8")]
    assert _citations(f"{s} section 1/2: origin") == [(1, "1"), (1, "2")]
    assert _citations(f"{s} 3 and {s} section 4.2") == [(1, "3"), (1, "4.2")]
    assert _citations(f"the pulse of {s} section\n    # 3, peak") == [(1, "3")]
    assert _citations(f"x\nchecked (magic; {s}\nsection 4) and") == [(2, "4")]
    assert _citations(f"{s} sections 3 and 6") == [(1, "3"), (1, "6")]
    assert _citations(f"{s}'s formulas, the {s} loc frame, as {s} does, {s}: dtype") == []
    assert _citations(f"{s} section 4, offsets 0..23") == [(1, "4")]


def test_sections_keep_the_first_numbers(spec):
    sections = _sections(spec)
    for number, title in FIRST_SECTIONS.items():
        assert number in sections, f"docs/spec.md lacks '## {number}.' ({title})"
        assert title in sections[number].lower(), f"section {number} is '{sections[number]}', cited as '{title}'"
    numbers = [int(n) for n in sections]
    assert numbers == list(range(1, len(numbers) + 1)), f"sections out of order or with gaps: {numbers}"


def test_subsections_sit_in_their_section(spec):
    current = None
    for line in spec.splitlines():
        if m := HEADING.match(line):
            current = m.group(1)
        elif m := SUBHEADING.match(line):
            assert m.group(1).split(".")[0] == current, f"subsection {m.group(1)} is under section {current}"


def test_every_spec_citation_resolves(spec):
    known = set(_sections(spec)) | set(_subsections(spec))
    found, broken = 0, []
    for path in _citing_files():
        for line, number in _citations(path.read_text(encoding="utf-8", errors="replace")):
            found += 1
            if number not in known:
                broken.append(f"{path.relative_to(ROOT)}:{line}: SPEC section {number}")
    assert not broken, "citations of docs/spec.md sections that do not exist:\n" + "\n".join(broken)
    assert found >= 50, f"only {found} SPEC citations found: is the scanner broken?"


def test_citations_cover_the_first_sections():
    cited = {n.split(".")[0] for p in _citing_files() for _, n in _citations(p.read_text(encoding="utf-8", errors="replace"))}
    assert set(FIRST_SECTIONS) <= cited, f"no citation found of sections {sorted(set(FIRST_SECTIONS) - cited)}"


# ------------------------------------------------------------------ the command line
def _verbs() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _long_options(parser: argparse.ArgumentParser) -> list[str]:
    out = []
    for a in parser._actions:
        if a.help == argparse.SUPPRESS or isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        out += [o for o in a.option_strings if o.startswith("--")][:1]
    return out


def test_spec_lists_every_verb(spec):
    verbs = _verbs()
    assert len(verbs) >= 13
    table = _body(spec, "8")
    missing = [v for v in verbs if not re.search(rf"^\| `ulaop {re.escape(v)}\b", table, re.M)]
    assert not missing, f"docs/spec.md section 8 has no row for the verb(s) {missing}"


def test_spec_lists_every_option(spec):
    text = _body(spec, "8")
    missing = ["--debug"] if not re.search(r"--debug\b", text) else []
    for verb, parser in _verbs().items():
        missing += [f"{verb} {o}" for o in _long_options(parser) if not re.search(rf"{re.escape(o)}(?![\w-])", text)]
    assert not missing, f"docs/spec.md section 8 does not mention the option(s) {missing}"


# ------------------------------------------------------------------ the frame
def _row(table: str, name: str) -> str | None:
    m = re.search(rf"^\| `{re.escape(name)}` \|.*$", table, re.M)
    return m.group(0) if m else None


def test_spec_lists_every_frame_kind_and_its_keys(spec):
    assert list(frame.REQUIRED_KEYS) == list(FrameKind)
    kinds = _body(spec, "4.4")
    listed = set(re.findall(r"^\| `(\w+)` \|", kinds, re.M))
    assert listed == set(FrameKind), f"section 4.4 lists {sorted(listed - set(FrameKind))} that are no FrameKind"
    for kind, keys in frame.REQUIRED_KEYS.items():
        row = _row(kinds, kind)
        assert row is not None, f"docs/spec.md section 4.4 has no row for frame kind {kind!r}"
        missing = [k for k in keys if f"`{k}`" not in row]
        assert not missing, f"section 4.4, kind {kind!r}: header key(s) {missing} not listed"
    common = _body(spec, "4.3")
    missing = [k for k in frame.COMMON_KEYS + ("run", "dtype") if f"`{k}`" not in common]
    assert not missing, f"docs/spec.md section 4.3 does not list the header key(s) {missing}"


def test_spec_states_the_layout(spec):
    layout = _body(spec, "4.1")
    assert f'`b"{frame.MAGIC.decode()}"`' in layout and f"u16 = {frame.VERSION}" in layout
    assert f"multiple of {frame.ALIGNMENT}" in layout
    assert all(d in _body(spec, "4.2") for d in frame.ALLOWED_DTYPES)


def _frame_error_reasons() -> set[str]:
    """The ``reason`` of every ``FrameError(message, reason)`` the codec raises."""
    tree = ast.parse((ROOT / "recordings" / "frame.py").read_text(encoding="utf-8"))
    return {
        node.args[1].value
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "FrameError" and len(node.args) == 2 and isinstance(node.args[1], ast.Constant)
    }


def test_spec_states_the_table_layouts(spec):
    body = _body(spec, "4")
    for kind, columns in (("loc", tables.LOC_COLUMNS), ("truth", tables.TRUTH_COLUMNS)):
        line = next(line for line in body.splitlines() if line.startswith(f"| `{kind}` |"))
        assert f"float32 `[N, {len(columns)}]`" in line, line


def test_spec_lists_every_rejection_reason(spec):
    reasons = _frame_error_reasons()
    assert {"magic", "version", "crc", "header"} <= reasons
    checks = _body(spec, "4.2")
    missing = sorted(r for r in reasons if _row(checks, r) is None)
    assert not missing, f"docs/spec.md section 4.2 has no row for FrameError reason(s) {missing}"


# ------------------------------------------------------------------ keys, recordings, control
def test_spec_lists_every_key(spec):
    keys = _body(spec, "5")
    s = "<s>"
    expected = [
        topics.config(s),
        topics.rf(s, "A"),
        topics.rf(s, "B"),
        topics.truth(s),
        topics.volume(s, "bmode"),
        topics.volume(s, "iq"),
        topics.motion(s),
        topics.loc(s),
        topics.status(s, "<node>"),
        topics.event(s),
        topics.control(s, "<node>"),
        topics.alive(s, "<node>", "<run>"),
    ]
    missing = [k for k in expected if f"`{k}`" not in keys]
    assert not missing, f"docs/spec.md section 5 does not list the key(s) {missing}"
    assert f"`{topics.UNBOUND_RUN}`" in _body(spec, "9.3")


def test_spec_lists_the_recording_names(spec):
    recordings = _body(spec, "6")
    for name in (topics.FRAME_ENCODING, topics.SESSION_METADATA):
        assert f"`{name}`" in recordings or f'"{name}"' in recordings, f"section 6 does not name {name!r}"
    missing = [f"{t} ({schema})" for t, schema in VIZ_TOPICS.items() if t not in recordings or schema not in recordings]
    assert not missing, f"docs/spec.md section 6 does not list the /viz topic(s) {missing}"


def test_spec_lists_every_control_command(spec):
    control = _body(spec, "11")
    missing = [c for c in COMMANDS if f'"command": "{c}"' not in control]
    assert not missing, f"docs/spec.md section 11 does not list the command(s) {missing}"
    for fields in COMMANDS.values():
        assert all(f"`{f}`" in control for f in fields)


# ------------------------------------------------------------------ event codes, node states
def _code_table(spec: str) -> dict[str, str]:
    """Code -> the level cell of its row in section 10.3."""
    table = {}
    for line in _body(spec, "10.3").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].startswith("`"):
            for code in re.findall(r"`([a-z_]+)`", cells[0]):
                table[code] = cells[1]
    return table


def test_spec_lists_every_event_code_at_its_level(spec):
    table = _code_table(spec)
    assert len(table) >= 40, f"only {len(table)} codes read from section 10.3: is the table parsed?"
    missing = sorted(c for c in EventCode if c not in table)
    assert not missing, f"docs/spec.md section 10.3 does not list the event code(s) {missing}"
    unknown = sorted(set(table) - set(EventCode))
    assert not unknown, f"docs/spec.md section 10.3 lists code(s) {unknown} that are not members of EventCode"
    wrong = sorted(f"{c} ({c.level}, listed {table[c]})" for c in EventCode if table[c] != c.level)
    assert not wrong, f"docs/spec.md section 10.3 gives another level for {wrong}"


def test_spec_lists_every_node_state(spec):
    sentence = re.search(r"`state`(.*?)`counters`", _body(spec, "10.1"), re.S)
    assert sentence is not None, "docs/spec.md section 10.1 has no `state` list before `counters`"
    listed = set(re.findall(r"`([a-z ]+)`", sentence.group(1)))
    assert listed == set(NodeState), f"section 10.1 lists {sorted(listed - set(NodeState))} that are no NodeState, lacks {sorted(set(NodeState) - listed)}"


# ------------------------------------------------------------------ the config
def _config_keys() -> set[str]:
    """Every key of the tables the config parser reads key by key (``t.get("key", ...)``
    or ``r.get``): [session], [probe], [sequence], [receive], the contract a recording
    states in full. The tables read field by field from a settings class are
    docs/config.md's (tests/test_config.py): a new key of theirs is its field and its row
    there."""
    tree = ast.parse((ROOT / "acquisition" / "config" / "_reading.py").read_text(encoding="utf-8"))
    keys = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "get" and getattr(node.func.value, "id", None) in ("t", "r"):
            if node.args and isinstance(node.args[0], ast.Constant):
                keys.add(node.args[0].value)
    return keys


def test_spec_lists_every_config_key(spec):
    keys = _config_keys()
    assert {"name", "pitch_m", "prf_hz", "fs_hz", "depth_m", "angles_deg"} <= keys
    config = _body(spec, "7")
    missing = sorted(k for k in keys if not re.search(rf"(?<![\w.]){re.escape(k)}(?!\w)", config))
    assert not missing, f"docs/spec.md section 7 does not list the config key(s) {missing}"
