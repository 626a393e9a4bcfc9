"""The report's pairing and error table against hand-made localizations and truth."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.report import Recorded, error_table, pair

GATE = 208e-6


def test_pairing_is_one_to_one_within_the_gate():
    truth = np.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    est = np.array([[10e-6, 0.0, 0.0], [20e-6, 0.0, 0.0], [1e-3, 300e-6, 0.0]])
    ei, ti, d = pair(est, truth, GATE)
    # both estimates near truth 0 compete for it: the nearer wins, the other is unpaired;
    # the third is beyond the gate of truth 1
    assert list(ei) == [0] and list(ti) == [0] and d[0] == pytest.approx(10e-6)
    assert pair(np.zeros((0, 3)), truth, GATE)[0].size == 0


def test_error_table_counts_recall_precision_and_errors_per_vessel():
    truth = {0: np.array([[0, 0, 0.013, 7, 2], [1e-3, 0, 0.013, 8, 1]], np.float32), 1: np.array([[0, 0, 0.014, 7, 2]], np.float32)}
    # loc rows: probe x y z, reference x y z, amplitude
    loc = {
        0: np.array([[0, 0, 0, 3e-6, 4e-6, 0.013, 1.0], [0, 0, 0, 5e-3, 0, 0.013, 1.0]], np.float32),  # a hit (5 um) and a false one
        1: np.zeros((0, 7), np.float32),  # a miss
    }
    rec = Recorded(loc=loc, motion={}, truth_pose={}, truth=truth, processed=2)
    s = error_table(rec, GATE, vessel=2)
    assert s.n_true == 2 and s.recall == pytest.approx(0.5) and s.precision == pytest.approx(0.5)
    assert s.errors_m == pytest.approx([5e-6], abs=1e-8)
    row = s.row()
    assert row["mean_um"] == pytest.approx(5.0, abs=0.01) and row["paired"] == 1
    everything = error_table(rec, GATE, vessel=None)
    assert everything.n_true == 3 and everything.recall == pytest.approx(1 / 3)
