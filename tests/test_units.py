"""The driver specification: one suite that every ULA-OP 256 backend must pass.

Every test here talks to units only through :class:`drivers.unit.interface.UnitDriver`, built by
the ``make_units`` factory for each backend in :data:`BACKENDS` (python-microscope's
testsuite idea): the simulated backend today, the USB backend over a virtual device when
it lands, the same specification for both. Expected values are computed here, from the
config, the rendered session, ``zlib`` and numpy, not taken from the drivers.
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from acquisition.config import builtin_config_path, parse_config
from drivers.sim import motion
from drivers.sim.backend import simulated_hardware, simulated_units
from drivers.unit.interface import BlockCorrupt, DeviceLost, UnitDriver, UnitError, UnitFault, UnitState, UnitStateError
from drivers.unit.safety import MAX_TEMPERATURE_C
from drivers.unit.settings import FaultSettings, LinkSettings
from drivers.usb_link.backend import UsbUnit
from drivers.usb_link.virtual import VirtualBus

READ_TIMEOUT_S = 2.0  # generous: a healthy read in these tests waits at most a few ms
RECONNECT_TIMEOUT_S = 1.0  # the USB driver's wait for a unit that left the bus


# --------------------------------------------------------------------------- backends
def _sim_backend(cfg, rendered, pacing: str, faults: FaultSettings, memory_bytes: float) -> dict[str, UnitDriver]:
    return simulated_units(cfg.units, rendered, cfg.sequence.prf_hz, pacing, faults, memory_bytes=memory_bytes)


def _usb_virtual_backend(cfg, rendered, pacing: str, faults: FaultSettings, memory_bytes: float) -> dict[str, UnitDriver]:
    bus = VirtualBus()
    for name, hardware in simulated_hardware(cfg.units, rendered, cfg.sequence.prf_hz, pacing, faults, memory_bytes=memory_bytes).items():
        bus.plug(hardware, serial=f"UO256-{name}")
    return {u.name: UsbUnit(u.name, f"UO256-{u.name}", backend=bus, reconnect_timeout_s=RECONNECT_TIMEOUT_S) for u in cfg.units}


# Each backend: (cfg, rendered, pacing, faults, memory_bytes) -> {unit name: UnitDriver}, both units
# joined by their sync link, not yet configured.
BACKENDS: dict[str, Callable[..., dict[str, UnitDriver]]] = {
    "sim": _sim_backend,
    "usb-virtual": _usb_virtual_backend,
}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request) -> str:
    return request.param


@pytest.fixture
def make_units(backend):
    """``make_units(cfg, rendered, pacing="fast", faults=FaultSettings(), memory_bytes=80e9)``;
    closes them after."""
    opened: list[UnitDriver] = []

    def make(cfg, rendered, pacing: str = "fast", faults: FaultSettings = FaultSettings(), memory_bytes: float = LinkSettings.memory_bytes) -> dict[str, UnitDriver]:
        units = BACKENDS[backend](cfg, rendered, pacing, faults, memory_bytes)
        opened.extend(units.values())
        return units

    yield make
    for unit in opened:
        unit.close()


@pytest.fixture
def cfg(quick_config):
    return quick_config


@pytest.fixture
def rendered(quick_rendered):
    return quick_rendered


def master_slave(cfg) -> tuple[str, str]:
    master = cfg.master.name
    return master, next(u.name for u in cfg.units if u.name != master)


def configure_all(units, cfg, mode: str = "stream") -> None:
    for u in cfg.units:
        units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes, mode)


def start_session(make_units, cfg, rendered, pacing: str = "fast", faults: FaultSettings = FaultSettings(), mode: str = "stream"):
    """Both units configured, armed and started in the documented order: slave first."""
    units = make_units(cfg, rendered, pacing, faults)
    configure_all(units, cfg, mode)
    master, slave = master_slave(cfg)
    for name in (slave, master):
        units[name].arm()
    for name in (slave, master):
        units[name].start()
    return units


def read_until_none(unit: UnitDriver, timeout_s: float = READ_TIMEOUT_S) -> list:
    blocks = []
    while (block := unit.read_block(timeout_s)) is not None:
        blocks.append(block)
    return blocks


def read_whole_run(unit: UnitDriver, timeout_s: float = 10.0) -> list:
    """Every block of the run, over reads that may come back empty (a stall, the link
    down), until the unit says its run is complete."""
    blocks, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        block = unit.read_block(0.05)
        if block is not None:
            blocks.append(block)
            continue
        status = unit.status()
        if status.run_complete:
            break
    return blocks


def read_session(units) -> dict[str, list]:
    return {name: read_until_none(unit) for name, unit in units.items()}


def expected_trigger_ns(epoch_ns: int, events, prf_hz: float) -> list[int]:
    """Trigger k of the master fires at epoch + k / PRF (SPEC section 4: master-clock ns)."""
    return [epoch_ns + round(k * 1e9 / prf_hz) for k in events]


def clock_error_ns(blocks, offset_ns: float, drift_ppm: float) -> np.ndarray:
    """Unit clock minus the model clock: trigger + offset + drift * (time since the first trigger)."""
    trig = np.array([t for b in blocks for t in b.trigger_ns], dtype=np.int64)
    clock = np.array([c for b in blocks for c in b.unit_clock_ns], dtype=np.int64)
    elapsed = (trig - trig[0]).astype(np.float64)
    return (clock - trig).astype(np.float64) - (offset_ns + drift_ppm * 1e-6 * elapsed)


def slope_quantum(blocks) -> float:
    """The slope resolution of whole-nanosecond clocks: 1 ns over the session's span.

    A 1e-9 slope moves the clock by 0.01 ns over quick.toml's 9.7 ms, far below the 1 ns
    tick, so the fit of integer timestamps is only good to about this.
    """
    return 1.0 / (blocks[-1].trigger_ns[-1] - blocks[0].trigger_ns[0])


def clock_fit(blocks) -> tuple[float, float]:
    """(slope, intercept ns) of unit clock minus trigger time against time since the first trigger."""
    # Differences in int64 first: float64 holds epoch nanoseconds only to ~256 ns.
    trig = np.array([t for b in blocks for t in b.trigger_ns], dtype=np.int64)
    clock = np.array([c for b in blocks for c in b.unit_clock_ns], dtype=np.int64)
    slope, intercept = np.polyfit((trig - trig[0]).astype(np.float64), (clock - trig).astype(np.float64), 1)
    return float(slope), float(intercept)


# --------------------------------------------------------------------------- state machine
def test_a_new_unit_is_idle(make_units, cfg, rendered):
    for name, unit in make_units(cfg, rendered).items():
        assert unit.name == name
        assert unit.status().state is UnitState.IDLE


def test_arm_before_configure_is_refused_naming_the_unit(make_units, cfg, rendered):
    for name, unit in make_units(cfg, rendered).items():
        with pytest.raises(UnitStateError, match=f"unit {name}"):
            unit.arm()
        assert unit.status().state is UnitState.IDLE


def test_start_before_arm_is_refused_naming_the_unit(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    configure_all(units, cfg)
    for name, unit in units.items():
        with pytest.raises(UnitStateError, match=f"unit {name}"):
            unit.start()
        assert unit.status().state is UnitState.CONFIGURED


def test_read_before_start_is_refused_naming_the_unit(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    for name, unit in units.items():
        with pytest.raises(UnitStateError, match=f"unit {name}"):
            unit.read_block(0.0)
    configure_all(units, cfg)
    for name, unit in units.items():
        with pytest.raises(UnitStateError, match=f"unit {name}"):
            unit.read_block(0.0)
        unit.arm()
        with pytest.raises(UnitStateError, match=f"unit {name}"):
            unit.read_block(0.0)


def test_master_refuses_to_start_before_the_slave_is_armed(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    configure_all(units, cfg)
    master, slave = master_slave(cfg)
    units[master].arm()
    with pytest.raises(UnitStateError, match=f"unit {master}"):
        units[master].start()
    assert units[master].status().state is UnitState.ARMED
    units[slave].arm()
    units[master].start()
    assert units[master].status().state is UnitState.RUNNING


def test_configure_refuses_a_voltage_above_the_probe_limit(make_units, cfg, rendered):
    too_high = dataclasses.replace(cfg.sequence, voltage_v=cfg.probe.max_voltage_v + 1.0)
    units = make_units(cfg, rendered)
    for u in cfg.units:
        with pytest.raises(UnitError, match=f"unit {u.name}"):
            units[u.name].configure(u, too_high, cfg.probe, cfg.volumes)
        assert units[u.name].status().state is UnitState.IDLE


def test_states_go_idle_configured_armed_running_stopped(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    master, slave = master_slave(cfg)
    states = lambda: {n: u.status().state for n, u in units.items()}  # noqa: E731
    assert states() == {master: UnitState.IDLE, slave: UnitState.IDLE}
    configure_all(units, cfg)
    assert states() == {master: UnitState.CONFIGURED, slave: UnitState.CONFIGURED}
    units[slave].arm()
    units[master].arm()
    assert states() == {master: UnitState.ARMED, slave: UnitState.ARMED}
    units[slave].start()
    units[master].start()
    assert states() == {master: UnitState.RUNNING, slave: UnitState.RUNNING}
    read_session(units)
    assert states() == {master: UnitState.RUNNING, slave: UnitState.RUNNING}
    units[master].stop()
    units[slave].stop()
    assert states() == {master: UnitState.STOPPED, slave: UnitState.STOPPED}


def test_blocks_arrive_in_volume_order_then_none(make_units, cfg, rendered):
    blocks = read_session(start_session(make_units, cfg, rendered))
    for name, got in blocks.items():
        assert [b.unit for b in got] == [name] * cfg.volumes
        assert [b.volume for b in got] == list(range(cfg.volumes))


def test_read_after_the_last_block_keeps_returning_none(make_units, cfg, rendered):
    units = start_session(make_units, cfg, rendered)
    read_session(units)
    for unit in units.values():
        assert unit.read_block(0.0) is None
        assert unit.read_block(0.01) is None


def test_blocks_read_before_stop_stay_valid_and_stopped_unit_can_be_rearmed(make_units, cfg, rendered):
    units = start_session(make_units, cfg, rendered)
    first = {name: unit.read_block(READ_TIMEOUT_S) for name, unit in units.items()}
    master, slave = master_slave(cfg)
    units[master].stop()
    units[slave].stop()
    for name, block in first.items():
        assert block.volume == 0
        assert np.array_equal(block.data, rendered.rf[name][0])
    for name in (slave, master):
        units[name].arm()
    for name in (slave, master):
        units[name].start()
    assert [b.volume for b in read_until_none(units[slave])] == list(range(cfg.volumes))


def test_close_is_idempotent_from_any_state(make_units, cfg, rendered):
    idle = make_units(cfg, rendered)
    running = start_session(make_units, cfg, rendered)
    for unit in (*idle.values(), *running.values()):
        unit.close()
        assert unit.status().state is UnitState.DISCONNECTED
        unit.close()
        assert unit.status().state is UnitState.DISCONNECTED


def test_a_closed_unit_refuses_commands_naming_the_unit(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    for u in cfg.units:
        units[u.name].close()
        with pytest.raises(UnitError, match=f"unit {u.name}"):
            units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes)


def test_context_manager_closes_the_unit(make_units, cfg, rendered):
    for unit in make_units(cfg, rendered).values():
        with unit as same:
            assert same is unit
        assert unit.status().state is UnitState.DISCONNECTED


# --------------------------------------------------------------------------- synchronization
def test_master_and_slave_blocks_of_a_volume_share_triggers_and_events(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    blocks = read_session(start_session(make_units, cfg, rendered))
    n_tx = cfg.sequence.n_tx
    for a, b in zip(blocks[master], blocks[slave], strict=True):
        assert a.volume == b.volume
        assert list(a.trigger_ns) == list(b.trigger_ns)
        assert len(a.trigger_ns) == n_tx
        assert a.event0 == b.event0 == a.volume * n_tx
        assert list(a.tx_index) == list(b.tx_index) == list(range(n_tx))


def test_triggers_are_spaced_by_the_pulse_repetition_interval(make_units, cfg, rendered):
    master, _ = master_slave(cfg)
    got = read_session(start_session(make_units, cfg, rendered))[master]
    epoch = got[0].trigger_ns[0]
    events = range(cfg.volumes * cfg.sequence.n_tx)
    assert [t for b in got for t in b.trigger_ns] == expected_trigger_ns(epoch, events, cfg.sequence.prf_hz)


def test_the_master_clock_is_the_trigger_time(make_units, cfg, rendered):
    master, _ = master_slave(cfg)
    for block in read_session(start_session(make_units, cfg, rendered))[master]:
        assert list(block.unit_clock_ns) == list(block.trigger_ns)


def test_slave_clock_follows_the_configured_offset_and_drift(make_units, cfg, rendered):
    _, slave = master_slave(cfg)
    unit = cfg.unit(slave)
    assert (unit.clock_offset_ns, unit.clock_drift_ppm) == (1500.0, 20.0)  # quick.toml
    blocks = read_session(start_session(make_units, cfg, rendered))[slave]
    slope, intercept = clock_fit(blocks)
    assert slope == pytest.approx(unit.clock_drift_ppm * 1e-6, abs=slope_quantum(blocks))
    assert intercept == pytest.approx(unit.clock_offset_ns, abs=2.0)
    assert np.abs(clock_error_ns(blocks, unit.clock_offset_ns, unit.clock_drift_ppm)).max() <= 1.0


def test_injected_drift_adds_to_the_configured_drift(make_units, cfg, rendered):
    _, slave = master_slave(cfg)
    faults = FaultSettings(drift_ppm={slave: 80.0})
    blocks = read_session(start_session(make_units, cfg, rendered, faults=faults))[slave]
    slope, intercept = clock_fit(blocks)
    assert slope == pytest.approx((20.0 + 80.0) * 1e-6, abs=slope_quantum(blocks))
    assert intercept == pytest.approx(1500.0, abs=2.0)
    assert np.abs(clock_error_ns(blocks, 1500.0, 20.0 + 80.0)).max() <= 1.0


# --------------------------------------------------------------------------- channel data
def test_block_data_is_the_rendered_channel_data(make_units, cfg, rendered):
    seq = cfg.sequence
    for name, got in read_session(start_session(make_units, cfg, rendered)).items():
        for block in got:
            assert block.data.dtype == np.int16
            assert block.data.shape == (seq.n_tx, 256, seq.n_samples)
            assert block.data.tobytes() == np.ascontiguousarray(rendered.rf[name][block.volume]).tobytes()


def test_block_crc_is_zlib_crc32_of_the_data_bytes(make_units, cfg, rendered):
    for got in read_session(start_session(make_units, cfg, rendered)).values():
        for block in got:
            assert block.crc32 == zlib.crc32(np.ascontiguousarray(block.data).tobytes())


def test_block_carries_the_receive_timing(make_units, cfg, rendered):
    for got in read_session(start_session(make_units, cfg, rendered)).values():
        for block in got:
            assert (block.fs_hz, block.t0_s) == (cfg.sequence.fs_hz, cfg.sequence.t0_s)


# --------------------------------------------------------------------------- pacing
def test_realtime_pacing_delivers_at_the_volume_rate(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    expected_s = cfg.volumes * cfg.sequence.n_tx / cfg.sequence.prf_hz
    t = time.monotonic()
    units = start_session(make_units, cfg, rendered, pacing="realtime")
    got, delivered_ns = [], []
    while (block := units[master].read_block(READ_TIMEOUT_S)) is not None:
        delivered_ns.append(time.time_ns())
        got.append(block)
    elapsed = time.monotonic() - t
    assert [b.volume for b in got] == list(range(cfg.volumes))
    assert elapsed >= 0.8 * expected_s
    # A block is in the unit's memory only once its last transmit was triggered.
    for block, at in zip(got, delivered_ns):
        assert at >= block.trigger_ns[-1] - 1
    assert [b.volume for b in read_until_none(units[slave])] == list(range(cfg.volumes))


def test_fast_pacing_delivers_without_waiting(make_units, cfg, rendered):
    units = start_session(make_units, cfg, rendered, pacing="fast")
    for unit in units.values():
        got = []
        while (block := unit.read_block(0.0)) is not None:
            got.append(block)
        assert [b.volume for b in got] == list(range(cfg.volumes))


# --------------------------------------------------------------------------- faults
def test_a_dropped_block_never_appears(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    blocks = read_session(start_session(make_units, cfg, rendered, faults=FaultSettings(drop=((slave, 2),))))
    assert [b.volume for b in blocks[slave]] == [0, 1, 3, 4, 5]
    assert [b.volume for b in blocks[master]] == list(range(cfg.volumes))


def test_faults_from_a_config_faults_table(make_units, cfg, rendered):
    text = builtin_config_path("quick").read_text() + '\n[faults]\ndrop = [["A", 1], ["B", 4]]\n'
    with_faults = parse_config(text, "quick+faults")
    assert with_faults.faults.drop == (("A", 1), ("B", 4))
    blocks = read_session(start_session(make_units, with_faults, rendered, faults=with_faults.faults))
    assert [b.volume for b in blocks["A"]] == [0, 2, 3, 4, 5]
    assert [b.volume for b in blocks["B"]] == [0, 1, 2, 3, 5]


def test_a_corrupt_block_is_refused_naming_unit_and_volume_and_reading_continues(make_units, cfg, rendered):
    _, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered, faults=FaultSettings(corrupt=((slave, 3),)))
    unit = units[slave]
    assert [unit.read_block(READ_TIMEOUT_S).volume for _ in range(3)] == [0, 1, 2]
    with pytest.raises(BlockCorrupt, match=f"unit {slave}.*volume 3") as info:
        unit.read_block(READ_TIMEOUT_S)
    assert (info.value.unit, info.value.volume) == (slave, 3)
    rest = read_until_none(unit)
    assert [b.volume for b in rest] == [4, 5]
    for block in rest:
        assert np.array_equal(block.data, rendered.rf[slave][block.volume])


def test_a_late_block_arrives_after_n_later_blocks_with_its_own_volume(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    blocks = read_session(start_session(make_units, cfg, rendered, faults=FaultSettings(late=((slave, 1, 2),))))
    assert [b.volume for b in blocks[slave]] == [0, 2, 3, 1, 4, 5]
    late = next(b for b in blocks[slave] if b.volume == 1)
    assert late.event0 == cfg.sequence.n_tx
    assert list(late.trigger_ns) == list(next(b for b in blocks[master] if b.volume == 1).trigger_ns)
    assert np.array_equal(late.data, rendered.rf[slave][1])


def test_a_block_late_past_the_end_arrives_last(make_units, cfg, rendered):
    _, slave = master_slave(cfg)
    blocks = read_session(start_session(make_units, cfg, rendered, faults=FaultSettings(late=((slave, 4, 3),))))
    assert [b.volume for b in blocks[slave]] == [0, 1, 2, 3, 5, 4]


def test_a_stall_loses_nothing(make_units, cfg, rendered):
    # In process a stall is one read without a block; over USB the driver clears the
    # halt and retries within the same read.
    _, slave = master_slave(cfg)
    unit = start_session(make_units, cfg, rendered, faults=FaultSettings(stall=((slave, 2),)))[slave]
    assert [b.volume for b in read_whole_run(unit)] == list(range(cfg.volumes))


def test_a_replugged_link_loses_nothing_and_the_unit_kept_acquiring(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered, pacing="realtime", faults=FaultSettings(replug=((slave, 2, 0.3),)))
    t0 = time.monotonic()
    blocks = {name: read_whole_run(unit) for name, unit in units.items()}
    assert time.monotonic() - t0 >= 0.3
    for name in (master, slave):
        assert [b.volume for b in blocks[name]] == list(range(cfg.volumes))
        for b in blocks[name]:
            assert np.array_equal(b.data, rendered.rf[name][b.volume])


def test_a_unit_off_the_bus_for_good_is_lost_within_a_bounded_time(make_units, cfg, rendered):
    _, slave = master_slave(cfg)
    unit = start_session(make_units, cfg, rendered, faults=FaultSettings(disconnect=((slave, 1),)))[slave]
    assert unit.read_block(READ_TIMEOUT_S).volume == 0
    t0 = time.monotonic()
    with pytest.raises(DeviceLost, match=f"unit {slave}"):
        unit.read_block(READ_TIMEOUT_S)
    assert time.monotonic() - t0 < RECONNECT_TIMEOUT_S + 1.0


def test_an_overheating_unit_stops_reports_the_fault_and_ends_its_partners_run(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered, faults=FaultSettings(overheat=((master, 3),)))
    got = [units[master].read_block(READ_TIMEOUT_S).volume for _ in range(3)]
    assert got == [0, 1, 2]
    with pytest.raises(UnitFault, match=f"unit {master}.*over-temperature"):
        units[master].read_block(READ_TIMEOUT_S)
    status = units[master].status()
    assert status.state is UnitState.FAULT and "over_temperature" in status.faults
    assert status.temperature_c > MAX_TEMPERATURE_C
    with pytest.raises(UnitFault, match=f"unit {master}"):
        units[master].read_block(READ_TIMEOUT_S)
    # no triggers after the trip: the slave's run ends with those fired before it
    slave_volumes = [b.volume for b in read_until_none(units[slave])]
    assert slave_volumes == list(range(len(slave_volumes)))
    units[master].close()
    assert units[master].status().state is UnitState.DISCONNECTED


def test_configure_refuses_a_prf_above_the_probe_limit(make_units, cfg, rendered):
    units = make_units(cfg, rendered)
    probe = dataclasses.replace(cfg.probe, max_prf_hz=cfg.sequence.prf_hz / 2)
    for u in cfg.units:
        with pytest.raises(UnitStateError, match=f"unit {u.name}.*max_prf_hz"):
            units[u.name].configure(u, cfg.sequence, probe, cfg.volumes)
        with pytest.raises(UnitStateError, match=f"unit {u.name}"):
            units[u.name].arm()  # nothing unchecked can be armed
        assert units[u.name].status().state is UnitState.IDLE


def test_burst_mode_delivers_once_the_whole_session_is_in_memory(make_units, cfg, rendered):
    units = start_session(make_units, cfg, rendered, pacing="realtime", mode="burst")
    master, _ = master_slave(cfg)
    first = units[master].read_block(READ_TIMEOUT_S)
    status = units[master].status()
    assert status.volumes_acquired == cfg.volumes  # the last trigger had fired
    blocks = read_session(units)
    blocks[master].insert(0, first)
    for got in blocks.values():
        assert [b.volume for b in got] == list(range(cfg.volumes))
        last_trigger = max(b.trigger_ns[-1] for b in got)
        assert time.time_ns() >= last_trigger


def test_burst_larger_than_the_units_memory_is_refused(make_units, cfg, rendered):
    session_bytes = cfg.volumes * cfg.sequence.n_tx * 256 * cfg.sequence.n_samples * 2
    units = make_units(cfg, rendered, memory_bytes=session_bytes - 1)
    for u in cfg.units:
        with pytest.raises(UnitStateError, match=f"unit {u.name}: burst .* does not fit"):
            units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes, "burst")
        units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes, "stream")


def test_a_disconnect_raises_device_lost_and_leaves_the_unit_disconnected(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered, faults=FaultSettings(disconnect=((slave, 3),)))
    unit = units[slave]
    assert [unit.read_block(READ_TIMEOUT_S).volume for _ in range(3)] == [0, 1, 2]
    with pytest.raises(DeviceLost, match=f"unit {slave}"):
        unit.read_block(READ_TIMEOUT_S)
    assert unit.status().state is UnitState.DISCONNECTED
    with pytest.raises(DeviceLost, match=f"unit {slave}"):
        unit.read_block(READ_TIMEOUT_S)
    unit.close()
    assert [b.volume for b in read_until_none(units[master])] == list(range(cfg.volumes))


@pytest.mark.parametrize("missed", [7, 10])  # mid-volume, and the first event of volume 2
def test_slave_missing_a_trigger_never_claims_one_it_did_not_receive(make_units, cfg, rendered, missed):
    master, slave = master_slave(cfg)
    n_tx = cfg.sequence.n_tx
    blocks = read_session(start_session(make_units, cfg, rendered, faults=FaultSettings(slave_missed_triggers=(missed,))))
    by_volume = {b.volume: b for b in blocks[master]}
    master_times = [t for b in blocks[master] for t in b.trigger_ns]
    slave_times = [t for b in blocks[slave] for t in b.trigger_ns]
    for block in blocks[slave]:
        same = list(block.trigger_ns) == list(by_volume[block.volume].trigger_ns)
        assert same == (block.volume < missed // n_tx), block.volume
    assert set(slave_times) <= set(master_times)
    assert len(set(slave_times)) == len(slave_times)
    assert master_times[missed] not in slave_times


# --------------------------------------------------------------------------- truth
def test_a_static_session_has_identity_truth_poses(cfg, rendered):
    assert cfg.sim.motion == "none"
    assert rendered.volumes == cfg.volumes
    for k in range(cfg.volumes):
        pose, _ = rendered.truth(k)
        assert np.array_equal(pose, np.eye(4))


PAPER_VOLUME_RATE_HZ = 3000.0 / 9  # 9 plane waves at a 3 kHz PRF
FIELD_CENTRE_M = np.array([0.0, 0.0, 0.02])  # the paper's field, 5-35 mm deep


def handheld(seed: int = 1) -> np.ndarray:
    """333 volumes (1 s) of handheld motion; each volume's time is that of its middle transmit."""
    times = (np.arange(333) + 4.0 / 9.0) / PAPER_VOLUME_RATE_HZ
    return motion.handheld_poses(times, FIELD_CENTRE_M, 384e-6, seed)


def centre_displacement_m(poses: np.ndarray) -> np.ndarray:
    """[n, 3] displacement of the field centre under each pose."""
    return poses[:, :3, :3] @ FIELD_CENTRE_M + poses[:, :3, 3] - FIELD_CENTRE_M


def test_handheld_motion_peaks_at_the_papers_384_um_over_one_second():
    peak = np.linalg.norm(centre_displacement_m(handheld()), axis=1).max()
    assert peak == pytest.approx(384e-6, rel=0.10)


def test_handheld_poses_are_rigid_and_start_at_identity():
    poses = handheld()
    assert poses.shape == (333, 4, 4)
    rot = poses[:, :3, :3]
    assert np.allclose(np.swapaxes(rot, 1, 2) @ rot, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    assert np.allclose(poses[:, 3], [0.0, 0.0, 0.0, 1.0])
    assert np.allclose(poses[0], np.eye(4), atol=1e-15)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_handheld_motion_has_a_tremor_peak_at_8_to_12_hz(seed):
    d = centre_displacement_m(handheld(seed))
    t = np.arange(len(d)) / PAPER_VOLUME_RATE_HZ
    # The slow drift over one second looks like a ramp; remove it and taper the ends so its
    # leakage does not bury the tremor band.
    resid = d - np.stack([np.polyval(np.polyfit(t, d[:, j], 1), t) for j in range(3)], axis=1)
    power = (np.abs(np.fft.rfft(resid * np.hanning(len(t))[:, None], axis=0)) ** 2).sum(axis=1)
    f = np.fft.rfftfreq(len(t), 1.0 / PAPER_VOLUME_RATE_HZ)
    band = lambda lo, hi: power[(f >= lo) & (f < hi)].sum()  # noqa: E731
    assert band(8, 12) > band(4, 8)
    assert band(8, 12) > band(12, 20)


def test_handheld_motion_is_a_pure_function_of_the_seed():
    assert np.array_equal(handheld(1), handheld(1))
    assert not np.allclose(centre_displacement_m(handheld(1)), centre_displacement_m(handheld(2)), atol=1e-6)


def test_burst_with_a_missed_trigger_still_downloads_what_the_slave_acquired(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered, faults=FaultSettings(slave_missed_triggers=(7,)), mode="burst")
    # the slave's last volume would need a trigger after the master's last: it has one fewer
    assert [b.volume for b in read_whole_run(units[slave])] == list(range(cfg.volumes - 1))
    assert [b.volume for b in read_whole_run(units[master])] == list(range(cfg.volumes))


def test_a_session_longer_than_the_rendering_plays_it_in_a_loop(make_units, cfg, rendered):
    longer = dataclasses.replace(cfg, volumes=2 * rendered.volumes + 1)
    blocks = read_session(start_session(make_units, longer, rendered))
    for name, got in blocks.items():
        assert [b.volume for b in got] == list(range(longer.volumes))
        for b in got:
            assert np.array_equal(b.data, rendered.rf[name][b.volume % rendered.volumes])
    assert np.array_equal(rendered.truth(rendered.volumes + 2)[0], rendered.truth(2)[0])


# --------------------------------------------------------------------------- realignment
def test_a_held_master_fires_the_rest_of_its_volume_then_nothing_until_resumed(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered)
    got = [units[master].read_block(READ_TIMEOUT_S) for _ in range(2)]  # fast pacing: reading fires
    assert units[master].hold() == 1
    assert units[master].hold() == 1  # the same while holding
    assert units[master].read_block(0.05) is None
    assert not units[master].status().run_complete
    assert [b.volume for b in read_until_none(units[slave], 0.05)] == [0, 1]  # the line is quiet for the slave too
    units[master].resume()
    got += read_until_none(units[master])
    assert [b.volume for b in got] == list(range(cfg.volumes))
    epoch = got[0].trigger_ns[0]
    assert [t for b in got for t in b.trigger_ns] == expected_trigger_ns(epoch, range(cfg.volumes * cfg.sequence.n_tx), cfg.sequence.prf_hz)  # a fast hold takes no time


def test_after_a_realtime_hold_the_triggers_carry_the_pause(make_units, cfg, rendered):
    # 6 volumes at 60 Hz last 0.5 s: at the quick 3000 Hz (10 ms) a loaded machine can
    # reach hold() after the last volume, and there is no boundary left to look at
    cfg = dataclasses.replace(cfg, sequence=dataclasses.replace(cfg.sequence, prf_hz=60.0))
    master, _ = master_slave(cfg)
    n_tx, pri_ns = cfg.sequence.n_tx, 1e9 / cfg.sequence.prf_hz
    units = start_session(make_units, cfg, rendered, pacing="realtime")
    first = units[master].read_block(READ_TIMEOUT_S)
    held_after = units[master].hold()
    time.sleep(0.1)
    units[master].resume()
    resumed_ns = time.time_ns()
    rest, delivered_ns = [], []
    while (block := units[master].read_block(READ_TIMEOUT_S)) is not None:
        rest.append(block)
        delivered_ns.append(time.time_ns())
    blocks = [first, *rest]
    assert [b.volume for b in blocks] == list(range(cfg.volumes))
    times = [t for b in blocks for t in b.trigger_ns]
    boundary = (held_after + 1) * n_tx
    gaps = np.diff(times)
    assert np.all(np.abs(np.delete(gaps, boundary - 1) - pri_ns) <= 1)  # one PRI apart, but across the hold
    # the pause, on the master's clock: the hold took effect at most a volume before its boundary
    assert gaps[boundary - 1] >= 0.1e9 - n_tx * pri_ns
    assert abs(times[boundary] - resumed_ns) < 0.05e9
    for block, at in zip(rest, delivered_ns):
        assert at >= block.trigger_ns[-1] - 1  # a timecode is that of a trigger already fired


@pytest.mark.parametrize("pacing", ["fast", "realtime"])
def test_a_slave_rearmed_while_the_master_holds_pairs_again_from_the_next_volume(make_units, cfg, rendered, pacing):
    master, slave = master_slave(cfg)
    n_tx = cfg.sequence.n_tx
    units = start_session(make_units, cfg, rendered, pacing=pacing, faults=FaultSettings(slave_missed_triggers=(7,)))
    early = [units[slave].read_block(READ_TIMEOUT_S) for _ in range(2)]
    held_after = units[master].hold()
    # fast: the slave's volume 1 fired through event 10, so the master holds after volume 2
    assert held_after == 2 if pacing == "fast" else held_after >= 1
    units[slave].rearm(held_after + 1)
    units[master].resume()
    blocks = read_session(units)
    by_volume = {b.volume: b for b in blocks[master]}
    assert list(by_volume) == list(range(cfg.volumes))
    assert list(early[0].trigger_ns) == list(by_volume[0].trigger_ns)
    assert list(early[1].trigger_ns) != list(by_volume[1].trigger_ns)  # the missed trigger's volume
    after = blocks[slave]
    assert [b.volume for b in after] == list(range(held_after + 1, cfg.volumes))
    for block in after:
        assert list(block.trigger_ns) == list(by_volume[block.volume].trigger_ns)
        assert block.event0 == block.volume * n_tx
        assert np.array_equal(block.data, rendered.rf[slave][block.volume])


def test_rearm_is_refused_unless_the_master_holds_at_that_volume(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = start_session(make_units, cfg, rendered)
    units[slave].read_block(READ_TIMEOUT_S)
    with pytest.raises(UnitStateError, match=f"unit {slave}: cannot re-arm at volume 2: the master is not holding"):
        units[slave].rearm(2)
    held_after = units[master].hold()
    with pytest.raises(UnitStateError, match=f"unit {slave}: cannot re-arm at volume {held_after + 2}: the master holds at event"):
        units[slave].rearm(held_after + 2)
    with pytest.raises(UnitStateError, match=f"unit {slave}: cannot re-arm at volume 0: it is at volume 1"):
        units[slave].rearm(0)
    with pytest.raises(UnitStateError, match=f"unit {slave}: rearm: volume must be a non-negative integer"):
        units[slave].rearm(-1)
    units[slave].rearm(held_after + 1)
    units[master].resume()
    assert [b.volume for b in read_until_none(units[slave])] == list(range(held_after + 1, cfg.volumes))


def test_only_a_master_holds_and_resumes_and_only_a_slave_rearms(make_units, cfg, rendered):
    master, slave = master_slave(cfg)
    units = make_units(cfg, rendered)
    configure_all(units, cfg)
    with pytest.raises(UnitStateError, match=f"unit {master}: cannot hold in state configured"):
        units[master].hold()
    units[slave].arm()
    units[master].arm()
    units[slave].start()
    units[master].start()
    with pytest.raises(UnitStateError, match=f"unit {slave}: cannot hold: only the master does"):
        units[slave].hold()
    with pytest.raises(UnitStateError, match=f"unit {slave}: cannot resume: only the master does"):
        units[slave].resume()
    with pytest.raises(UnitStateError, match=f"unit {master}: cannot rearm: only a slave does"):
        units[master].rearm(1)
    units[master].resume()  # not holding: nothing happens
    assert [b.volume for b in read_until_none(units[master])] == list(range(cfg.volumes))
