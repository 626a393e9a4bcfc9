"""The physics of a simulated session: scene, probe motion, channel data, ground truth.

:class:`SessionPhysics` renders any volume on its own (every random draw is a pure
function of the seed and the volume index), for both units at once, as int16 per unit in
SPEC section 3 timing. :func:`render_session` renders a whole session ahead into the
cache (:mod:`drivers.sim.cache`) so that playback can keep 333 volumes/s.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numba as nb
import numpy as np

from drivers.sim import bubble, echoes, motion, scenes
from drivers.unit.settings import BubbleModel, ProbeMotion, ProbeSettings, Scene, SequenceSettings, SimSettings, UnitSettings
from processing import acoustics
from processing.transforms import apply_pose, invert_pose

FULL_SCALE = 32767
HEADROOM = 0.5  # volume 0's peak sits at half of full scale: later volumes may be brighter
BUBBLE_SOLVE_RATE_HZ = 500e6  # Marmottant integration output rate (32 points per 7.8 MHz period)
BUBBLE_RING_S = 4e-6  # the echo is followed this long after the pulse (ring-down)
WIRE_DEPTH_FRACTION = 0.5  # the wire sits in the middle of the depth window
FIELD_EXACT_POINTS = 256  # up to this many scatterers (points, bubbles) get the field computed exactly


@dataclass(frozen=True)
class SessionPhysics:
    """Everything needed to render the session's channel data and its ground truth."""

    probe: ProbeSettings
    sequence: SequenceSettings
    units: tuple[UnitSettings, ...]
    sim: SimSettings
    volumes: int
    depth_m: tuple[float, float]
    half_width_m: float

    # ------------------------------------------------------------------ timing and motion
    def volume_time_s(self, volume: int | np.ndarray) -> np.ndarray:
        """Time of each volume's snapshot: its middle transmit, from the session start.

        A volume is rendered as one snapshot (9 transmits span 3 ms, in which the probe
        moves ~20 um at tremor speeds and the fastest bubble 30 um); the truth pose and
        bubble positions refer to the same instant.
        """
        n_tx = self.sequence.n_tx
        return (np.asarray(volume) * n_tx + (n_tx - 1) / 2.0) / self.sequence.prf_hz

    @property
    def field_centre_m(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.5 * (self.depth_m[0] + self.depth_m[1])])

    @cached_property
    def poses(self) -> np.ndarray:
        """True probe pose of every volume, [volumes, 4, 4] (SPEC section 1)."""
        if self.sim.motion == ProbeMotion.NONE:
            return motion.static_poses(self.volumes)
        times = self.volume_time_s(np.arange(self.volumes))
        return motion.handheld_poses(times, self.field_centre_m, self.sim.motion_peak_m, self.sim.seed)

    # ------------------------------------------------------------------ scene
    @cached_property
    def static_scatterers(self) -> scenes.Scatterers:
        sim, wl = self.sim, self.sequence.wavelength_m
        parts = []
        if sim.scene == Scene.POINTS:
            parts.append(scenes.points(sim.points_m))
        if sim.scene == Scene.WIRE:
            depth = self.depth_m[0] + WIRE_DEPTH_FRACTION * (self.depth_m[1] - self.depth_m[0])
            parts.append(scenes.wire(depth, self.half_width_m, wl))
        if sim.scene in (Scene.SPECKLE, Scene.PAPER):
            parts.append(scenes.speckle(self.depth_m, self.half_width_m, sim.speckle_density_per_mm3, sim.seed))
        merged = scenes.merge(*parts)
        # in depth order: a chunk of neighbours then lands on nearby samples of each channel,
        # and the splat's writes stay in cache (1.27x faster for the paper's speckle)
        order = np.argsort(merged.positions_m[:, 2], kind="stable")
        return scenes.Scatterers(merged.positions_m[order], merged.amplitudes[order])

    @property
    def vessels(self) -> tuple[scenes.Vessel, ...]:
        return (scenes.y_vessel(), scenes.s_vessel()) if self.sim.scene == Scene.PAPER else ()

    def bubbles(self, volume: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bubbles of a volume: reference-frame positions [n, 3], ids [n], vessel ids [n]."""
        duration = self.volume_time_s(self.volumes - 1)
        return scenes.bubbles_at(self.vessels, float(self.volume_time_s(volume)), float(duration), self.sim.seed)

    def truth(self, volume: int) -> tuple[np.ndarray, np.ndarray]:
        """(true pose [4, 4], float32 [n, 5] rows x, y, z (reference), bubble id, vessel id)."""
        pos, ids, vids = self.bubbles(volume)
        rows = np.concatenate([pos, ids[:, None], vids[:, None]], axis=1).astype(np.float32)
        return self.poses[volume], rows

    # ------------------------------------------------------------------ echoes
    @cached_property
    def geometry(self) -> echoes.EchoGeometry:
        seq = self.sequence
        return echoes.EchoGeometry(
            element_pos_m=self.probe.element_positions(),
            directions=seq.directions(),
            sound_speed_m_s=seq.sound_speed_m_s,
            carrier_hz=seq.center_frequency_hz,
            element_width_m=self.probe.element_width_m,
            t0_s=seq.t0_s,
            fs_hz=seq.fs_hz,
            n_samples=seq.n_samples,
        )

    @cached_property
    def bubble_waveform(self) -> echoes.EchoWaveform:
        """The bubble's received echo, solved once per session for the transmitted burst.

        The Marmottant echo (drivers.sim.bubble) at the drive pressure, passed through the
        receive response (the same Gaussian band-pass as the burst, so that a linear point
        scatterer gives exactly a(t)), scaled so its envelope peak is ``bubble_gain_db``
        above a unit tissue scatterer's. The linear model uses a(t) itself.
        """
        seq = self.sequence
        f0, cycles = seq.center_frequency_hz, seq.pulse_cycles
        sigma = acoustics.pulse_sigma_s(f0, cycles)
        t = np.arange(-6 * sigma, 6 * sigma + BUBBLE_RING_S, 1.0 / BUBBLE_SOLVE_RATE_HZ)
        if self.sim.bubble_model == BubbleModel.LINEAR:
            rf = acoustics.two_way_pulse(t, f0, cycles)
        else:
            pressure = seq.voltage_v * self.probe.tx_sensitivity_pa_per_v
            scattered = bubble.marmottant_echo(t, pressure, f0, cycles)
            k = np.arange(-int(6 * sigma * BUBBLE_SOLVE_RATE_HZ), int(6 * sigma * BUBBLE_SOLVE_RATE_HZ) + 1) / BUBBLE_SOLVE_RATE_HZ
            response = np.exp(-0.5 * (k / sigma) ** 2) * np.cos(2 * np.pi * f0 * k)
            rf = np.convolve(scattered, response, mode="same")
        table = echoes.EchoWaveform.from_rf(t, rf, f0, seq.fs_hz)
        gain = 10 ** (self.sim.bubble_gain_db / 20.0) / np.abs(table.env).max()
        return echoes.EchoWaveform((table.env * gain).astype(np.complex64), table.t0_s, table.rate_hz)

    def render_float(self, volume: int) -> np.ndarray:
        """Noise-free RF of every element, float32 [n_tx, 512, n_samples] (arbitrary units)."""
        g = self.geometry
        inv = invert_pose(self.poses[volume])
        env = np.zeros((self.sequence.n_tx, len(self.probe.elements), g.n_samples), np.complex64)
        static = self.static_scatterers
        if len(static.amplitudes):
            pos = apply_pose(inv, static.positions_m)
            echoes.add_pulse_echoes(env, g, pos, static.amplitudes, self.transmit_at(pos), self.sequence.pulse_cycles)
        bubble_ref, _, _ = self.bubbles(volume)
        if len(bubble_ref):
            pos = apply_pose(inv, bubble_ref)
            echoes.add_waveform_echoes(env, g, pos, np.ones(len(pos)), self.transmit_at(pos), self.bubble_waveform)
        return echoes.envelope_to_rf(env, g)

    def transmit_at(self, positions_m: np.ndarray) -> echoes.TransmitAt:
        """The finite aperture's transmit field at scatterers of the probe frame: computed
        for few (the points and bubbles that are localized), read off a table for many."""
        if len(positions_m) <= FIELD_EXACT_POINTS:
            return echoes.TransmitAt(*self._field(positions_m))
        return echoes.TransmitAt(*self.transmit_table.at(positions_m))

    def _field(self, positions_m: np.ndarray):
        g, seq = self.geometry, self.sequence
        return acoustics.finite_aperture_transmit(positions_m, g.directions, g.element_pos_m, g.sound_speed_m_s, g.carrier_hz, seq.pulse_cycles, g.element_width_m)

    @cached_property
    def transmit_table(self) -> acoustics.TransmitField:
        """The transmit field over the receive box and as far as the probe moves around it."""
        g, margin = self.geometry, self.sim.motion_peak_m + acoustics.FIELD_TABLE_SPACING_M[0]
        half = self.half_width_m + margin
        box = ((-half, half), (-half, half), (max(self.depth_m[0] - margin, 1e-4), self.depth_m[1] + margin))
        return acoustics.TransmitField.over(box, acoustics.FIELD_TABLE_SPACING_M, g.directions, g.element_pos_m, g.sound_speed_m_s, g.carrier_hz, self.sequence.pulse_cycles, g.element_width_m)

    @cached_property
    def scale(self) -> tuple[float, float]:
        """(counts per unit of RF, noise RMS in counts), fixed for the whole session.

        Set from volume 0: its peak lands at HEADROOM of full scale and the noise RMS at
        ``snr_db`` below that peak.
        """
        peak = float(np.abs(self.render_float(0)).max())
        if peak == 0.0:
            raise ValueError("sim: the scene gives no echo inside the receive window (check sim.points_m and receive.depth_m)")
        counts = HEADROOM * FULL_SCALE / peak
        return counts, HEADROOM * FULL_SCALE / 10 ** (self.sim.snr_db / 20.0)

    def render(self, volume: int) -> dict[str, np.ndarray]:
        """Channel data of one volume per unit: int16 [n_tx, 256, n_samples], channel c of
        unit u being grid element ``u.elements[c]``."""
        counts, noise_rms = self.scale
        rf = self.render_float(volume)
        data = np.empty(rf.shape, np.int16)
        _quantize(rf.reshape(-1), np.float32(counts), self.channel_noise(volume, rf.shape).reshape(-1), np.float32(noise_rms), data.reshape(-1))
        return {u.name: np.ascontiguousarray(data[:, self.probe.array_indices(u.elements), :]) for u in self.units}

    def channel_noise(self, volume: int, shape: tuple[int, ...]) -> np.ndarray:
        """Unit-RMS white Gaussian noise, float32 ``shape``: its first and second halves
        drawn from their own streams of the seed and volume, in two threads (numpy's
        generator releases the GIL; one stream was the render's largest serial part)."""
        noise = np.empty(shape, np.float32)
        flat = noise.reshape(-1)
        halves = ((flat[: flat.size // 2], 0), (flat[flat.size // 2 :], 1))
        fill = lambda part: np.random.default_rng([self.sim.seed, 2, volume, part[1]]).standard_normal(out=part[0], dtype=np.float32)  # noqa: E731
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(fill, halves))
        return noise


@nb.njit(parallel=True, cache=True)
def _quantize(rf, counts, noise, noise_rms, out):
    """``out = rint(clip(rf counts + noise noise_rms))`` as int16, in float32 as numpy would."""
    for k in nb.prange(rf.size):
        v = rf[k] * counts + noise[k] * noise_rms
        out[k] = np.int16(np.rint(min(max(v, np.float32(-FULL_SCALE - 1)), np.float32(FULL_SCALE))))
