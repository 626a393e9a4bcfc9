"""Rendered sessions on disk, so simulated units play back at the PRF and reruns are free.

A cache entry is a folder named by the hash of everything the physics depends on; its
arrays are plain ``.npy`` files (read without pickle, memory-mapped), and ``complete.json``
is written last, so an interrupted render is never mistaken for a finished one.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drivers.sim.simulator import SessionPhysics

# Bump when a change to the physics changes rendered data. 4: the transmit field of the finite,
# sparse aperture (acoustics.finite_aperture_transmit) instead of the ideal plane wave.
PHYSICS_VERSION = "4"


def cache_root(configured: str | None = None) -> Path:
    if configured:
        return Path(configured).expanduser()
    env = os.environ.get("ULAOP_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")  # the XDG base directory spec: only an absolute path counts
    return (Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache") / "ulaop-stream"


def physics_key(physics: SessionPhysics) -> str:
    """Hash of what the rendered data depends on (not pacing, not where it is cached)."""
    sim = asdict(physics.sim)
    sim.pop("pacing")
    sim.pop("cache_dir")
    spec = {
        "version": PHYSICS_VERSION,
        "probe": asdict(physics.probe),
        "sequence": asdict(physics.sequence),
        "units": [(u.name, list(u.elements)) for u in physics.units],
        "sim": sim,
        "volumes": physics.volumes,
        "depth_m": list(physics.depth_m),
        "half_width_m": physics.half_width_m,
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=list).encode()).hexdigest()[:24]


@dataclass(frozen=True)
class RenderedSession:
    """A finished cache entry, memory-mapped read-only."""

    path: Path
    rf: dict[str, np.ndarray]  # unit -> int16 [volumes, n_tx, 256, n_samples]
    poses: np.ndarray  # float64 [volumes, 4, 4]
    truth_rows: np.ndarray  # float32 [n, 5]
    truth_index: np.ndarray  # int64 [volumes + 1]: rows of volume k are index[k]:index[k+1]

    def truth(self, volume: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose and bubbles of ``volume`` (a session longer than the rendering loops it)."""
        volume %= self.volumes
        lo, hi = self.truth_index[volume], self.truth_index[volume + 1]
        return self.poses[volume], np.asarray(self.truth_rows[lo:hi])

    @property
    def volumes(self) -> int:
        return int(self.poses.shape[0])


def open_rendered(path: Path, units: tuple[str, ...]) -> RenderedSession | None:
    """The entry at ``path`` if it is complete, else None."""
    if not (path / "complete.json").exists():
        return None
    load = lambda name: np.load(path / name, mmap_mode="r", allow_pickle=False)  # noqa: E731
    return RenderedSession(
        path=path,
        rf={u: load(f"rf-{u}.npy") for u in units},
        poses=np.load(path / "poses.npy", allow_pickle=False),
        truth_rows=load("truth.npy"),
        truth_index=np.load(path / "truth_index.npy", allow_pickle=False),
    )


def render_session(physics: SessionPhysics, root: Path | None = None, progress: Callable[[int, int], None] | None = None) -> RenderedSession:
    """Render (or reuse) every volume of the session into the cache.

    Safe against concurrent callers (both units' drivers may ask at once): the first
    renders under an exclusive lock, the others wait and then reuse its result.
    """
    root = cache_root(physics.sim.cache_dir) if root is None else root
    path = root / physics_key(physics)
    names = tuple(u.name for u in physics.units)
    path.mkdir(parents=True, exist_ok=True)
    with open(path / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = open_rendered(path, names)
        if done is not None:
            return done
        seq = physics.sequence
        shape = (physics.volumes, seq.n_tx, 256, seq.n_samples)
        rf = {u: np.lib.format.open_memmap(path / f"rf-{u}.npy", mode="w+", dtype=np.int16, shape=shape) for u in names}
        rows, index = [], [0]
        for k in range(physics.volumes):
            for u, data in physics.render(k).items():
                rf[u][k] = data
            rows.append(physics.truth(k)[1])
            index.append(index[-1] + len(rows[-1]))
            if progress:
                progress(k + 1, physics.volumes)
        for m in rf.values():
            m.flush()
        np.save(path / "poses.npy", physics.poses)
        np.save(path / "truth.npy", np.concatenate(rows) if rows else np.zeros((0, 5), np.float32))
        np.save(path / "truth_index.npy", np.asarray(index, np.int64))
        (path / "complete.json").write_text(json.dumps({"key": path.name, "physics_version": PHYSICS_VERSION, "volumes": physics.volumes}))
        return open_rendered(path, names)
