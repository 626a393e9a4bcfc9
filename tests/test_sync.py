"""The volume assembler: halves of one event only, every irregularity reported."""

import numpy as np
import pytest

from drivers.sync import VolumeAssembler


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
    assert done == [] and [p.code for p in problems] == ["trigger_mismatch"]
    assert "volume 3" in problems[0].message


def test_a_missing_half_is_dropped_after_a_bounded_wait_and_a_late_one_is_refused():
    asm = VolumeAssembler(("A", "B"), max_pending=4)
    asm.add("A", 0, *block(0))
    problems = []
    for v in range(1, 6):
        for u in "AB":
            problems += asm.add(u, v, *block(v))[1]
    assert [(p.code, p.volume, p.units) for p in problems] == [("incomplete", 0, ("B",))]
    done, late = asm.add("B", 0, *block(0))
    assert done == [] and [p.code for p in late] == ["late"]
    assert len(asm._closed) <= 4  # bounded bookkeeping


def test_duplicates_and_the_end_of_stream():
    asm = VolumeAssembler(("A", "B"))
    asm.add("A", 7, *block(7))
    assert [p.code for p in asm.add("A", 7, *block(7))[1]] == ["duplicate"]
    assert [(p.code, p.volume) for p in asm.flush()] == [("incomplete", 7)]
    with pytest.raises(ValueError, match="unit: 'C'"):
        asm.add("C", 8, *block(8))
