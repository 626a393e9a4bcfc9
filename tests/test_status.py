"""Status counters (SPEC section 10.1): the dataclasses that write and read them."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest

from acquisition.runtime.status import AcquireCounters, DriverCounters, ProcessingCounters, RecorderCounters, ReplayCounters, ViewCounters
from acquisition.session import sync

SPEC = Path(__file__).resolve().parents[1] / "docs" / "spec.md"
KINDS = {"driver-<unit>": DriverCounters, "recorder": RecorderCounters, "processing": ProcessingCounters, "view": ViewCounters, "replay": ReplayCounters, "acquire": AcquireCounters}


def test_a_recorders_counters_go_out_flat_and_come_back_whole():
    c = RecorderCounters(frames=3, lost=1)
    c.held_seq["ulaop/s/rf/A"] = 4
    c.bad_frames["version"] += 2
    wire = c.wire()
    assert wire == {
        "other_run": 0,
        "held_seq:ulaop/s/rf/A": 4,
        "frames": 3,
        "bytes": 0,
        "lost": 1,
        "out_of_order": 0,
        "backlog_frames": 0,
        "backlog_bytes": 0,
        "max_backlog_bytes": 0,
        "bad_frames_version": 2,
    }
    assert RecorderCounters.parse(wire) == c


def test_a_status_from_a_peer_is_read_without_trusting_it():
    got = DriverCounters.parse({"blocks": 7, "bytes": "many", "backlog": True, "rearms": 1.5, "link_stalls": 2, "unknown": 9, 3: 4})
    assert (got.blocks, got.bytes, got.backlog, got.rearms, dict(got.link)) == (7, 0, 0, 0, {"stalls": 2})
    for junk in (None, [], "counters", 12):
        assert ProcessingCounters.parse(junk) == ProcessingCounters()
    assert RecorderCounters.parse({}).held_seq["never/held"] == 0  # a key not held yet reads 0


def test_a_misspelt_counter_is_an_error_not_a_silent_zero():
    c = DriverCounters()
    with pytest.raises(AttributeError):
        c.blcks = 1  # noqa: B018 - the point: slots refuse it
    with pytest.raises(AttributeError):
        _ = ProcessingCounters.parse({"blocks": 1}).blcks


def test_every_sync_problem_has_its_counter():
    raised = set(re.findall(r'SyncProblem\(\s*"(\w+)"', Path(sync.__file__).read_text()))
    assert raised and raised <= set(sync.PROBLEM_CODES)
    assert {*sync.PROBLEM_CODES, "processing_error"} <= {f.name for f in fields(ProcessingCounters)}


def test_the_spec_table_names_every_counter_of_each_kind():
    """docs/spec.md section 10.1 and the dataclasses say the same: a counter added to one
    and not the other fails here (a family ``link_<kind>`` is compared as ``link_<``)."""
    text = SPEC.read_text()
    table = text[text.index("### 10.1 Status") : text.index("### 10.2")]
    rows = dict(re.findall(r"^\| `?([\w<>-]+)`? \| (.*) \|$", table, re.M))
    assert set(KINDS) <= set(rows)
    common = {"other_run", "held_seq:<"}
    assert {re.sub(r"<\w+>$", "<", n) for n in re.findall(r"`([\w:<>]+)`", rows["any"])} == common
    for node, kind in KINDS.items():
        documented = {re.sub(r"<\w+>$", "<", n) for n in re.findall(r"`([\w:<>]+)`", rows[node].split("(rates")[0])}
        if kind is ProcessingCounters:  # "and one per sync problem code"
            documented |= set(sync.PROBLEM_CODES)
        coded = {f.name if "prefix" not in f.metadata else f.metadata["prefix"] + "<" for f in fields(kind)} - common
        assert coded == documented, node
