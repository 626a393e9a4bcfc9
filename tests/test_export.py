"""USTB UFF export: what a USTB user reads back, with pyuff-ustb's own reader and h5py.

Expected values come from the int16 arrays put into the frames and from SPEC's formulas,
computed here: nothing is taken from the exporter's helpers.
"""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest
import pyuff_ustb as uff

from recordings.export import ArrayGeometry, export_uff
from recordings.frame import FrameError, encode

N_ELEMENTS, N_CH, N_TX, N_SAMPLES = 512, 256, 3, 64
PITCH_M = 3.0e-4
FS_HZ, T0_S, C_M_S, FC_HZ, PRF_HZ = 15.625e6, 2.5e-6, 1540.0, 3.7e6, 3000.0
# (ax, ay) with both non-zero: there USTB's azimuth differs from ax.
ANGLES_DEG = [(-10.0, 10.0), (0.0, 0.0), (20.0, -15.0)]
SESSION = "t"
COMPLETE = (0, 1, 3)  # volumes sent by both units
ONLY_A = 2  # volume whose unit-B half never arrived
# Arrival order: B before A, volume 3 completes before 0 and 1.
ORDER = [("B", 3), ("A", 0), ("A", 3), ("A", ONLY_A), ("B", 1), ("B", 0), ("A", 1)]
PERMUTED = ("A", 1)  # this frame's rows are transmits [2, 0, 1], not [0, 1, 2]


def spec_direction(ax: float, ay: float) -> np.ndarray:
    """SPEC section 3: n = (sin ax, sin ay, sqrt(1 - sin^2 ax - sin^2 ay))."""
    return np.array([math.sin(ax), math.sin(ay), math.sqrt(1 - math.sin(ax) ** 2 - math.sin(ay) ** 2)])


def make_geometry(n_tx: int = N_TX, seed: int = 7) -> ArrayGeometry:
    rng = np.random.default_rng(seed)
    sites = np.sort(rng.choice(32 * 32, N_ELEMENTS, replace=False))
    row, col = np.divmod(sites, 32)
    positions = np.stack([(col - 15.5) * PITCH_M, (row - 15.5) * PITCH_M, np.zeros(N_ELEMENTS)], axis=1)
    # Unit A drives the even elements, B the odd ones, each in a shuffled channel order.
    unit_elements = {
        "A": rng.permutation(np.arange(0, N_ELEMENTS, 2)).tolist(),
        "B": rng.permutation(np.arange(1, N_ELEMENTS, 2)).tolist(),
    }
    return ArrayGeometry(
        element_positions_m=positions,
        element_width_m=2.7e-4,
        pitch_m=PITCH_M,
        center_frequency_hz=FC_HZ,
        sound_speed_m_s=C_M_S,
        fs_hz=FS_HZ,
        t0_s=T0_S,
        angles_rad=np.deg2rad(ANGLES_DEG[:n_tx]),
        prf_hz=PRF_HZ,
        pulse_cycles=3,
        unit_elements=unit_elements,
    )


def rf_frame(unit: str, volume: int, data: np.ndarray, tx_index=None, seq: int = 0, **header) -> bytes:
    n_tx = data.shape[0]
    tx_index = list(range(n_tx)) if tx_index is None else list(tx_index)
    base = {
        "kind": "rf",
        "session": SESSION,
        "seq": seq,
        "stamp_ns": 1_765_000_000_000_000_000 + volume,
        "unit": unit,
        "volume": volume,
        "event0": volume * n_tx,
        "tx_index": tx_index,
        # Row i fired at a time that encodes (unit, volume, transmit) for the checks below.
        "trigger_ns": [trigger_ns(unit, volume, t) for t in tx_index],
        "unit_clock_ns": [trigger_ns(unit, volume, t) + 5 for t in tx_index],
        "fs_hz": FS_HZ,
        "t0_s": T0_S,
    }
    base.update(header)
    return encode(base, data)


def trigger_ns(unit: str, volume: int, transmit: int) -> int:
    return 1_000_000 * volume + 1000 * transmit + (7 if unit == "B" else 0)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Three complete volumes and one with unit A only, exported once."""
    geo = make_geometry()
    rng = np.random.default_rng(11)
    recorded = {(u, v): rng.integers(-32768, 32768, (N_TX, N_CH, N_SAMPLES), dtype=np.int16) for u, v in ORDER}
    frames = []
    for seq, (u, v) in enumerate(ORDER):
        tx_index = [2, 0, 1] if (u, v) == PERMUTED else None
        frames.append((f"ulaop/{SESSION}/rf/{u}", rf_frame(u, v, recorded[(u, v)], tx_index, seq=seq)))
    path = tmp_path_factory.mktemp("export") / "session.uff"
    summary = export_uff(iter(frames), geo, path)
    channel_data = uff.Uff(str(path)).read("channel_data")
    return geo, recorded, path, summary, channel_data


def test_channel_data_has_ustb_dimensions_time_channel_wave_frame(session):
    _, _, _, _, cd = session
    assert cd.data.shape == (N_SAMPLES, N_ELEMENTS, N_TX, len(COMPLETE))
    assert cd.data.dtype == np.int16
    assert cd.N_frames == len(COMPLETE) and cd.N_waves == N_TX and cd.N_elements == N_ELEMENTS


def test_sample_of_unit_b_channel_c_appears_at_its_element(session):
    geo, recorded, _, _, cd = session
    data = cd.data
    frame_of = {v: f for f, v in enumerate(COMPLETE)}
    # Hand-picked (unit, volume, transmit, channel, sample).
    for unit, volume, t, c, s in [("B", 0, 0, 0, 0), ("B", 3, 2, 255, 63), ("B", 1, 1, 17, 40), ("A", 0, 1, 3, 5)]:
        element = geo.unit_elements[unit][c]
        assert data[s, element, t, frame_of[volume]] == recorded[(unit, volume)][t, c, s]
    # Unit B's channel 0 is an odd element, and not element 1 (the maps are shuffled).
    assert geo.unit_elements["B"][0] % 2 == 1
    assert geo.unit_elements["B"][0] != 1


def test_every_channel_of_both_units_is_at_its_element(session):
    geo, recorded, _, _, cd = session
    expected = np.zeros((N_SAMPLES, N_ELEMENTS, N_TX, len(COMPLETE)), dtype=np.int16)
    for f, volume in enumerate(COMPLETE):
        for unit in ("A", "B"):
            rows = [2, 0, 1] if (unit, volume) == PERMUTED else [0, 1, 2]
            for i, t in enumerate(rows):
                for c, element in enumerate(geo.unit_elements[unit]):
                    expected[:, element, t, f] = recorded[(unit, volume)][i, c, :]
    np.testing.assert_array_equal(cd.data, expected)


def test_rows_of_a_frame_go_to_the_wave_its_tx_index_names(session):
    geo, recorded, _, _, cd = session
    unit, volume = PERMUTED
    element = geo.unit_elements[unit][9]
    # Row 0 of the frame is transmit 2.
    np.testing.assert_array_equal(cd.data[:, element, 2, COMPLETE.index(volume)], recorded[PERMUTED][0, 9, :])


def test_volume_with_one_unit_missing_is_skipped_and_counted(session):
    _, _, path, summary, _ = session
    assert summary.volumes_exported == len(COMPLETE)
    assert summary.incomplete_volumes == (ONLY_A,)
    assert summary.volumes_skipped == 1
    assert summary.path == path and path.exists()
    assert not path.with_name(path.name + ".partial").exists()
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["ulaop/rf/volume"][:], COMPLETE)  # ascending, though 3 completed first
        assert f["ulaop/rf/volume"].attrs["unit"] == "1"


def test_volumes_arriving_in_any_order_are_written_in_volume_order(tmp_path):
    geo = make_geometry()
    rng = np.random.default_rng(5)
    volumes = rng.permutation(9)  # cycles of several lengths once sorted
    recorded = {(u, int(v)): rng.integers(-9, 9, (N_TX, N_CH, 2), dtype=np.int16) for v in volumes for u in "AB"}
    frames = [(u, rf_frame(u, v, recorded[(u, v)])) for (u, v) in recorded]
    path = tmp_path / "order.uff"
    export_uff(frames, geo, path)
    with h5py.File(path, "r") as f:
        assert f["ulaop/rf/volume"][:].tolist() == list(range(9))
        data = f["channel_data/data"]  # [frame, wave, element, sample] on disk
        for v in range(9):
            for u in "AB":
                np.testing.assert_array_equal(data[v][:, geo.unit_elements[u], :], recorded[(u, v)])


def test_sampling_timing_and_pulse_match_the_geometry(session):
    _, _, _, _, cd = session
    assert cd.sampling_frequency == FS_HZ
    assert cd.initial_time == T0_S
    assert cd.sound_speed == C_M_S
    assert cd.modulation_frequency == 0.0  # RF data
    assert cd.PRF == PRF_HZ
    assert cd.pulse.center_frequency == FC_HZ


def test_probe_holds_element_positions_in_element_order(session):
    geo, _, _, _, cd = session
    assert type(cd.probe) is uff.Probe
    assert cd.probe.N_elements == N_ELEMENTS
    np.testing.assert_array_equal(cd.probe.xyz, geo.element_positions_m)
    np.testing.assert_array_equal(cd.probe.width, np.full(N_ELEMENTS, 2.7e-4))
    np.testing.assert_array_equal(cd.probe.height, np.full(N_ELEMENTS, 2.7e-4))
    np.testing.assert_array_equal(cd.probe.theta, 0.0)
    np.testing.assert_array_equal(cd.probe.phi, 0.0)


def test_plane_wave_source_lies_at_infinity_along_spec_direction(session):
    _, _, _, _, cd = session
    assert len(cd.sequence) == N_TX
    for wave, (ax_deg, ay_deg) in zip(cd.sequence, ANGLES_DEG):
        ax, ay = math.radians(ax_deg), math.radians(ay_deg)
        assert wave.wavefront == uff.Wavefront.plane
        assert math.isinf(wave.source.distance)
        assert wave.delay == 0.0 and wave.sound_speed == C_M_S
        # The direction as pyuff-ustb's Point defines it for this azimuth and elevation.
        unit = uff.Point(distance=1.0, azimuth=wave.source.azimuth, elevation=wave.source.elevation).xyz
        np.testing.assert_allclose(unit, spec_direction(ax, ay), rtol=0, atol=1e-12)
    # The check has teeth: taking (ax, ay) as (azimuth, elevation) points elsewhere.
    ax, ay = np.deg2rad(ANGLES_DEG[2])
    naive = uff.Point(distance=1.0, azimuth=ax, elevation=ay).xyz
    assert np.max(np.abs(naive - spec_direction(ax, ay))) > 1e-3


def test_single_transmit_sequence_reads_back_as_one_plane_wave(tmp_path):
    geo = make_geometry(n_tx=1)
    data = np.ones((1, N_CH, 8), dtype=np.int16)
    frames = [(u, rf_frame(u, 0, data)) for u in ("A", "B")]
    path = tmp_path / "one.uff"
    export_uff(frames, geo, path)
    wave = uff.Uff(str(path)).read("channel_data").sequence
    assert isinstance(wave, uff.Wave) and wave.wavefront == uff.Wavefront.plane
    unit = uff.Point(distance=1.0, azimuth=wave.source.azimuth, elevation=wave.source.elevation).xyz
    np.testing.assert_allclose(unit, spec_direction(*np.deg2rad(ANGLES_DEG[0])), atol=1e-12)


def test_trigger_times_are_kept_per_unit_in_wave_order(session):
    _, _, path, _, _ = session
    with h5py.File(path, "r") as f:
        trig, clock = f["ulaop/rf/trigger_ns"], f["ulaop/rf/unit_clock_ns"]
        assert trig.shape == (len(COMPLETE), 2, N_TX) and trig.attrs["unit"] == "ns"
        assert list(trig.attrs["units"]) == ["A", "B"]
        for f_i, volume in enumerate(COMPLETE):
            for k, unit in enumerate("AB"):
                for t in range(N_TX):
                    assert trig[f_i, k, t] == trigger_ns(unit, volume, t)
                    assert clock[f_i, k, t] == trigger_ns(unit, volume, t) + 5


def test_channel_data_dataset_carries_the_attributes_pyuff_writes(session, tmp_path):
    _, _, path, _, _ = session
    reference = tmp_path / "reference.uff"
    uff.ChannelData(data=np.zeros((4, 2, 1, 1), np.int16)).write(str(reference), "channel_data", ignore_missing_compulsory_fields=True)
    with h5py.File(path, "r") as ours, h5py.File(reference, "r") as theirs:
        a, b = dict(ours["channel_data/data"].attrs), dict(theirs["channel_data/data"].attrs)
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
        assert dict(ours["channel_data"].attrs)["class"] == "uff.channel_data"
    # The /ulaop group (no "class" attribute) does not disturb pyuff-ustb's file index.
    assert "channel_data=ChannelData" in repr(uff.Uff(str(path)))


def test_geometry_and_channel_maps_are_recorded(session):
    geo, _, path, _, _ = session
    with h5py.File(path, "r") as f:
        g = f["ulaop/geometry"]
        np.testing.assert_array_equal(g["element_positions_m"][:], geo.element_positions_m)
        assert g["element_positions_m"].attrs["unit"] == "m"
        np.testing.assert_array_equal(g["angles_rad"][:], np.deg2rad(ANGLES_DEG))
        assert g["angles_rad"].attrs["unit"] == "rad"
        for unit in ("A", "B"):
            assert g[f"unit_elements/{unit}"][:].tolist() == list(geo.unit_elements[unit])
        assert g.attrs["pitch_m"] == PITCH_M and g.attrs["pulse_cycles"] == 3
        assert f["ulaop"].attrs["session"] == SESSION


def _common(kind: str, seq: int) -> dict:
    return {"kind": kind, "session": SESSION, "seq": seq, "stamp_ns": 1_765_000_000_000_000_000 + seq}


def test_extra_frames_are_plain_datasets_with_units(tmp_path):
    geo = make_geometry()
    rng = np.random.default_rng(3)
    rf = [(u, rf_frame(u, 0, np.zeros((N_TX, N_CH, 4), np.int16))) for u in ("A", "B")]
    grid = {"origin_m": [-0.004, -0.004, 0.005], "spacing_m": [0.0005, 0.0005, 0.0002], "n_tx": N_TX}
    iq = [(rng.normal(size=(4, 3, 5)) + 1j * rng.normal(size=(4, 3, 5))).astype(np.complex64) for _ in range(2)]
    bmode = rng.normal(size=(4, 3, 5)).astype(np.float32)
    poses = [np.eye(4) + 0.01 * rng.normal(size=(4, 4)) for _ in range(2)]
    locs = [rng.normal(size=(4, 7)).astype(np.float32), rng.normal(size=(2, 7)).astype(np.float32)]
    truth_rows = rng.normal(size=(3, 5)).astype(np.float32)
    config = {"session": {"name": SESSION, "volumes": 2}}
    motion = [{"stage": "affine", "quality": 0.5}, {"stage": "two-stage", "quality": 0.75}]
    extra = [
        ("c", encode({**_common("config", 0), "config": config})),
        ("iq", encode({**_common("volume", 0), "volume": 0, "mode": "iq", **grid}, iq[0])),
        ("bm", encode({**_common("volume", 0), "volume": 0, "mode": "bmode", **grid}, bmode)),
        ("iq", encode({**_common("volume", 1), "volume": 1, "mode": "iq", **grid}, iq[1])),
        ("m", encode({**_common("motion", 0), "volume": 0, "matrix": poses[0].tolist(), **motion[0]})),
        ("m", encode({**_common("motion", 1), "volume": 1, "matrix": poses[1].tolist(), **motion[1]})),
        ("l", encode({**_common("loc", 0), "volume": 0}, locs[0])),
        ("l", encode({**_common("loc", 1), "volume": 1})),  # no localizations: no payload
        ("l", encode({**_common("loc", 2), "volume": 2}, locs[1])),
        ("t", encode({**_common("truth", 0), "volume": 0, "matrix": poses[0].tolist()}, truth_rows)),
        ("s", encode({**_common("status", 0), "node": "p", "state": "run", "counters": {}, "rates": {}})),
    ]
    path = tmp_path / "extra.uff"
    summary = export_uff(rf, geo, path, extra=extra)
    assert summary.extra_frames == {"config": 1, "volume": 3, "motion": 2, "loc": 3, "truth": 1}
    assert summary.extra_ignored == 1

    # the volumes as USTB beamformed data, read back by pyuff-ustb: its scan is every
    # voxel's position from origin_m and spacing_m, its frames the volumes in order
    nx, ny, nz = bmode.shape
    axes = [np.asarray(grid["origin_m"])[i] + np.asarray(grid["spacing_m"])[i] * np.arange(n) for i, n in enumerate((nx, ny, nz))]
    voxel = (2, 1, 3)  # ix, iy, iz
    for mode, volumes in (("iq", iq), ("bmode", [bmode])):
        b_data = uff.Uff(str(path)).read(f"b_data_{mode}")
        data = np.asarray(b_data.data)
        assert data.shape == (nx * ny * nz, 1, 1, len(volumes))
        for k, want in enumerate(volumes):
            np.testing.assert_array_equal(data[:, 0, 0, k].reshape(nx, ny, nz), want)
        xyz = np.asarray(b_data.scan.xyz)
        p = (voxel[0] * ny + voxel[1]) * nz + voxel[2]
        np.testing.assert_allclose(xyz[p], [axes[0][voxel[0]], axes[1][voxel[1]], axes[2][voxel[2]]], rtol=1e-12)
        assert np.iscomplexobj(data) == (mode == "iq")
        assert float(b_data.modulation_frequency) == (geo.center_frequency_hz if mode == "iq" else 0.0)
    with h5py.File(path, "r") as f:
        assert f["ulaop/volume/iq/volume"][:].tolist() == [0, 1]
        np.testing.assert_array_equal(f["ulaop/volume/iq/volume"].attrs["origin_m"], grid["origin_m"])
        np.testing.assert_array_equal(f["ulaop/volume/bmode/volume"].attrs["spacing_m"], grid["spacing_m"])

        m = f["ulaop/motion"]
        np.testing.assert_array_equal(m["matrix"][:], np.stack(poses))
        assert m["matrix"].attrs["unit"] == "m"
        assert m["volume"][:].tolist() == [0, 1]
        assert [s.decode() if isinstance(s, bytes) else s for s in m["stage"][:]] == ["affine", "two-stage"]
        np.testing.assert_array_equal(m["quality"][:], [0.5, 0.75])

        pts = f["ulaop/loc/points"]
        np.testing.assert_array_equal(pts[:], np.concatenate(locs))
        assert list(pts.attrs["unit"]) == ["m"] * 6 + ["1"]
        assert len(pts.attrs["columns"]) == 7
        assert f["ulaop/loc/row_volume"][:].tolist() == [0, 0, 0, 0, 2, 2]

        t = f["ulaop/truth"]
        np.testing.assert_array_equal(t["matrix"][0], poses[0])
        np.testing.assert_array_equal(t["points"][:], truth_rows)
        assert list(t["points"].attrs["unit"]) == ["m", "m", "m", "1", "1"]
        assert t["row_volume"][:].tolist() == [0, 0, 0]

        assert json.loads(f["ulaop/config"][()]) == config


def test_no_rf_frames_is_a_one_line_value_error_and_leaves_no_file(tmp_path):
    path = tmp_path / "none.uff"
    with pytest.raises(ValueError, match="no rf frames") as info:
        export_uff([], make_geometry(), path)
    assert "\n" not in str(info.value)
    assert not path.exists() and not path.with_name(path.name + ".partial").exists()


def test_a_corrupt_frame_raises_frame_error_naming_its_topic(tmp_path):
    good = rf_frame("A", 0, np.zeros((N_TX, N_CH, 4), np.int16))
    bad = bytearray(rf_frame("B", 0, np.zeros((N_TX, N_CH, 4), np.int16)))
    bad[-1] ^= 0xFF
    path = tmp_path / "bad.uff"
    with pytest.raises(FrameError, match="ulaop/t/rf/B") as info:
        export_uff([("ulaop/t/rf/A", good), ("ulaop/t/rf/B", bytes(bad))], make_geometry(), path)
    assert info.value.reason == "crc"
    assert not path.exists()


def test_rf_frame_with_another_sampling_rate_than_the_geometry_is_rejected(tmp_path):
    frames = [("rf/A", rf_frame("A", 0, np.zeros((N_TX, N_CH, 4), np.int16), fs_hz=2 * FS_HZ))]
    with pytest.raises(ValueError, match="fs_hz"):
        export_uff(frames, make_geometry(), tmp_path / "x.uff")


def test_second_frame_of_the_same_unit_and_volume_is_rejected(tmp_path):
    data = np.zeros((N_TX, N_CH, 4), np.int16)
    frames = [("rf/A", rf_frame("A", 0, data)), ("rf/B", rf_frame("B", 0, data)), ("rf/A", rf_frame("A", 0, data))]
    with pytest.raises(ValueError, match="second rf frame"):
        export_uff(frames, make_geometry(), tmp_path / "x.uff")


def test_channel_maps_must_give_every_element_exactly_once():
    geo = make_geometry()
    maps = {u: list(e) for u, e in geo.unit_elements.items()}
    maps["B"][0] = maps["A"][0]  # one element twice, another never
    with pytest.raises(ValueError, match="exactly one channel"):
        ArrayGeometry(**{**geo.__dict__, "unit_elements": maps})
