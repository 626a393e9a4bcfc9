"""The probe's limits, checked before any unit may fire.

The same rules run in three places: the config validation (a wrong file is refused with
the key), the host side of every driver's ``configure`` (a driver never sends, and so
never arms, a sequence these rules refuse), and the unit's own firmware (the device
model), so a host bug cannot fire outside the probe's limits either.
"""

from __future__ import annotations

from drivers.unit import interface  # the module, not its names: interface imports this one
from drivers.unit.settings import ProbeSettings, SequenceSettings

# Front-end temperature at which a unit trips and stops transmitting.
MAX_TEMPERATURE_C = 55.0


def sequence_problem(sequence: SequenceSettings, probe: ProbeSettings) -> tuple[str, str] | None:
    """(config key, what is wrong) for the first limit the sequence breaks, or None."""
    if sequence.voltage_v > probe.max_voltage_v:
        return "sequence.voltage_v", f"{sequence.voltage_v:g} V exceeds the probe's limit probe.max_voltage_v = {probe.max_voltage_v:g} V"
    if sequence.prf_hz > probe.max_prf_hz:
        return "sequence.prf_hz", f"{sequence.prf_hz:g} Hz exceeds the probe's limit probe.max_prf_hz = {probe.max_prf_hz:g} Hz"
    return None


def check_sequence(unit: str, sequence: SequenceSettings, probe: ProbeSettings) -> None:
    """Raise :class:`UnitStateError` naming the unit if the sequence breaks a probe limit."""
    problem = sequence_problem(sequence, probe)
    if problem:
        raise interface.UnitStateError(f"unit {unit}: refuses the sequence: {problem[0]}: {problem[1]}")
