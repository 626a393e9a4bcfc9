"""The volume assembler: halves of one event only, every irregularity reported."""

import re

import numpy as np
import pytest

from acquisition.runtime.vocabulary import EventCode
from acquisition.session.sync import DRIFT_TOLERANCE_PPM, ClockMonitor, TriggerCount, VolumeAssembler


def block(volume, offset_ns=0):
    return [volume * 9_000_000 + i * 333_333 + offset_ns for i in range(9)], np.full(3, volume)


def test_pairs_blocks_of_the_same_event_in_any_order():
    asm = VolumeAssembler(("A", "B"))
    got = []
    for unit, v in [("A", 0), ("A", 1), ("B", 1), ("B", 0), ("B", 2), ("A", 2)]:
        done, problems = asm.add(unit, v, *block(v))
        assert problems == []
        got += done
    assert [v for v, _ in got] == [1, 0, 2]
    assert all(set(h) == {"A", "B"} and h["A"][0] == v == h["B"][0] for v, h in got)


def test_never_joins_halves_of_different_triggers():
    asm = VolumeAssembler(("A", "B"))
    asm.add("A", 3, *block(3))
    done, problems = asm.add("B", 3, *block(3, offset_ns=333_333))  # the slave's trigger was the next one
    assert done == [] and [(p.code, p.units) for p in problems] == [(EventCode.MISSED_TRIGGER, ("B",))]
    assert "volume 3" in problems[0].message and "unit B missed a trigger" in problems[0].message


def test_halves_of_unrelated_triggers_are_a_mismatch_naming_both_units():
    asm = VolumeAssembler(("A", "B"))
    a, payload = block(3)
    b = list(a)
    b[2], b[5] = a[2] + 1000, a[5] - 1000  # neither unit is consistently late
    asm.add("A", 3, a, payload)
    done, problems = asm.add("B", 3, b, payload)
    assert done == [] and [(p.code, p.units) for p in problems] == [(EventCode.TRIGGER_MISMATCH, ("A", "B"))]


def test_a_missing_half_is_dropped_after_a_bounded_wait_and_a_late_one_is_refused():
    asm = VolumeAssembler(("A", "B"), max_pending=4)
    asm.add("A", 0, *block(0))
    problems = []
    for v in range(1, 6):
        for u in "AB":
            problems += asm.add(u, v, *block(v))[1]
    assert [(p.code, p.volume, p.units) for p in problems] == [(EventCode.INCOMPLETE, 0, ("B",))]
    done, late = asm.add("B", 0, *block(0))
    assert done == [] and [p.code for p in late] == [EventCode.LATE]
    assert len(asm._closed) <= 4  # bounded bookkeeping


def test_duplicates_and_the_end_of_stream():
    asm = VolumeAssembler(("A", "B"))
    asm.add("A", 7, *block(7))
    assert [p.code for p in asm.add("A", 7, *block(7))[1]] == [EventCode.DUPLICATE]
    assert [(p.code, p.volume) for p in asm.flush()] == [(EventCode.INCOMPLETE, 7)]
    with pytest.raises(ValueError, match="unit: 'C'"):
        asm.add("C", 8, *block(8))


def clock_blocks(offset_ns: float, drift_ppm: float, volumes: int = 20, pri_ns: int = 333_333, n_tx: int = 9, epoch: int = 1_700_000_000_000_000_000):
    """Trigger times and a unit clock with a known offset and drift (whole ns, as a unit's)."""
    for v in range(volumes):
        trig = [epoch + (v * n_tx + i) * pri_ns for i in range(n_tx)]
        yield trig, [t + round(offset_ns + drift_ppm * 1e-6 * (t - epoch)) for t in trig]


def test_clock_monitor_recovers_a_known_offset_and_drift():
    mon = ClockMonitor({"B": (0.0, 0.0)}, drift_tolerance_ppm=1e9, offset_tolerance_ns=1e12)
    for trig, clock in clock_blocks(1500.0, 80.0):
        mon.add("B", trig, clock)
    offset, drift = mon.fit("B")
    assert offset == pytest.approx(1500.0, abs=1.0)
    assert drift == pytest.approx(80.0, abs=0.01)


def test_a_calibrated_drift_is_no_problem_and_an_extra_one_is_reported_once():
    calibrated = ClockMonitor({"B": (1500.0, 20.0)})
    assert [p for trig, clock in clock_blocks(1500.0, 20.0) for p in calibrated.add("B", trig, clock)] == []
    extra = 20.0 + 1.6 * DRIFT_TOLERANCE_PPM
    faulty = ClockMonitor({"B": (1500.0, 20.0)})
    problems = [p for trig, clock in clock_blocks(1500.0, extra) for p in faulty.add("B", trig, clock)]
    assert [(p.code, p.units) for p in problems] == [(EventCode.CLOCK_DRIFT, ("B",))]
    reported = float(re.search(r"drifts ([-+\d.]+) ppm", problems[0].message).group(1))
    assert reported == pytest.approx(80.0, abs=2.0)  # fitted over the first ~1 ms: 1 ns ticks


def test_a_clock_offset_beyond_tolerance_is_reported():
    mon = ClockMonitor({"B": (1500.0, 0.0)})
    problems = [p for trig, clock in clock_blocks(1500.0 + 5000.0, 0.0) for p in mon.add("B", trig, clock)]
    assert [(p.code, p.units) for p in problems] == [(EventCode.CLOCK_OFFSET, ("B",))]


def test_no_verdict_before_the_triggers_span_a_millisecond():
    mon = ClockMonitor({"B": (0.0, 0.0)})
    trig, clock = next(clock_blocks(0.0, 500.0))
    assert mon.add("B", trig[:3], clock[:3]) == []  # 0.67 ms of triggers
    assert mon.fit("B") is None
    assert [p.code for p in mon.add("B", trig[3:], clock[3:])] == [EventCode.CLOCK_DRIFT]


PRI_NS, N_TX = 1e9 / 3000.0, 5
EPOCH_NS = 1_700_000_000_000_000_000


def slave_block(volume, missed=(), since=0):
    """(volume, event0, trigger_ns) of a slave that counts its own events from ``since``
    and did not see the master's triggers ``missed``: each fires one event later."""
    times = []
    for own in range(volume * N_TX, (volume + 1) * N_TX):
        event = own
        for m in sorted(missed):
            event += since <= m <= event
        times.append(EPOCH_NS + round(event * PRI_NS))
    return volume, volume * N_TX, times


def test_a_slave_finds_the_trigger_it_missed_in_its_own_timecodes():
    count = TriggerCount(PRI_NS)
    assert count.add(*slave_block(0, missed=(7,))) == (0, 0)
    assert count.add(*slave_block(1, missed=(7,))) == (1, 1)  # transmit 2 of volume 1 fired at event 8
    assert count.add(*slave_block(2, missed=(7,))) == (1, 0)  # still misaligned, nothing new
    assert count.add(*slave_block(3, missed=(7, 18))) == (2, 1)
    assert count.misaligned_since == 1 and count.missed == 2


def test_a_block_delivered_late_is_judged_like_any_other():
    count = TriggerCount(PRI_NS)
    for v in (0, 2, 3):
        count.add(*slave_block(v, missed=(12,)))
    assert count.missed == 1 and count.misaligned_since == 2
    assert count.add(*slave_block(1, missed=(12,))) == (0, 0)  # volume 1 came before the miss


def test_after_a_rearm_the_count_starts_afresh_from_the_next_block():
    count = TriggerCount(PRI_NS)
    count.add(*slave_block(1, missed=(7,)))
    count.reset()
    assert count.misaligned_since is None
    pause_ns = 12_345_678  # the master's hold: every later timecode is that much later
    volume, event0, times = slave_block(4, since=20)
    assert count.add(volume, event0, [t + pause_ns for t in times]) == (0, 0)
    volume, event0, times = slave_block(5, since=20)
    assert count.add(volume, event0, [t + pause_ns for t in times]) == (0, 0)


def _paired_when_one_unit_downloads_first(max_pending: int, volumes: int) -> int:
    asm = VolumeAssembler(("A", "B"), max_pending)
    paired = 0
    for unit in "AB":  # a burst: unit A's whole download, then unit B's
        for v in range(volumes):
            done, _ = asm.add(unit, v, *block(v))
            paired += len(done)
    return paired


def test_a_burst_session_waits_for_the_whole_burst_and_a_stream_for_tens_of_volumes():
    import dataclasses

    from acquisition.config import builtin_config_path, load_config
    from acquisition.nodes.processing_node import BURST_PAIRING_BYTES, pairing_window

    paper = load_config(builtin_config_path("paper"))  # burst: 333 volumes of 3.54 MB halves
    assert pairing_window(paper) == paper.volumes == 333
    assert _paired_when_one_unit_downloads_first(pairing_window(paper), 333) == 333
    assert _paired_when_one_unit_downloads_first(64, 333) < 333 - 200  # the old fixed window
    streamed = dataclasses.replace(paper, link=dataclasses.replace(paper.link, mode="stream", bandwidth_bytes_s=2e9))
    assert pairing_window(streamed) == 64
    longer = dataclasses.replace(paper, volumes=20_000)  # 71 GB per unit: bounded by memory, not by the burst
    assert pairing_window(longer) == BURST_PAIRING_BYTES // paper.sequence.bytes_per_volume < 1000
