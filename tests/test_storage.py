"""Free space at a recording's destination (issue 11): the check before a session, the
watch during it, and the refusal of ``ulaop validate`` and ``ulaop acquire``."""

from __future__ import annotations

import math
import shutil

import pytest

from acquisition.cli import main
from acquisition.config import builtin_config_path, derived_figures, expected_recording_bytes, parse_config
from recordings.storage import CHUNK_BYTES, LOW_S, RESERVE_MIN_BYTES, DiskSignal, DiskSpaceError, DiskWatch, check_fits, format_bytes, free_bytes

MB = 1_000_000
MiB = 2**20


class Disk:
    """A fake file system: ``capacity`` free bytes less what the recording wrote, read by
    a counted ``free_space`` callable."""

    def __init__(self, free: int):
        self.free = free
        self.reads = 0

    def __call__(self, path) -> int:
        self.reads += 1
        return self.free


def record(watch: DiskWatch, disk: Disk, rate_bytes_s: float, seconds: float, *, written: int = 0, t: float = 0.0, dt: float = 0.05):
    """Write at ``rate_bytes_s`` for ``seconds``, updating the watch every ``dt``; the
    disk loses what is written. Stops at a STOP, as the recorder does. Returns (signals
    with their times, bytes written, t)."""
    signals = []
    for _ in range(int(round(seconds / dt))):
        t += dt
        step = int(rate_bytes_s * dt)
        written += step
        disk.free -= step
        s = watch.update(written, t)
        if s is not None:
            signals.append((s, t))
        if s is DiskSignal.STOP:
            break
    return signals, written, t


def test_free_bytes_of_an_output_not_made_yet_is_its_nearest_existing_directorys(tmp_path):
    assert abs(free_bytes(tmp_path / "not" / "yet" / "s.mcap") - shutil.disk_usage(tmp_path).free) < 64 * MiB


def test_a_session_that_fits_passes_and_returns_the_free_space(tmp_path):
    assert check_fits(tmp_path / "s.mcap", 1 * MB, free_space=Disk(10**9)) == 10**9


def test_a_session_that_does_not_fit_is_refused_naming_the_path_and_both_sizes(tmp_path):
    with pytest.raises(DiskSpaceError) as err:
        check_fits(tmp_path / "s.mcap", 12.3e9, free_space=Disk(8_100_000_000))
    message = str(err.value)
    assert str(tmp_path / "s.mcap") in message and "12.3 GB" in message and "8.1 GB" in message


def test_the_reserve_to_close_the_file_counts_against_the_free_space(tmp_path):
    free = 100 * MiB
    check_fits(tmp_path, free - RESERVE_MIN_BYTES, free_space=Disk(free))
    with pytest.raises(DiskSpaceError):
        check_fits(tmp_path, free - RESERVE_MIN_BYTES + 1, free_space=Disk(free))


def test_bytes_read_in_decimal_units():
    assert [format_bytes(n) for n in (512, 1.5e3, 3.54e6, 2.36e9, 8.4e13)] == ["512 B", "1.5 kB", "3.54 MB", "2.36 GB", "84 TB"]


def test_disk_low_fires_once_when_less_than_30_s_fits_at_the_measured_rate():
    rate = 100 * MB
    disk = Disk(60 * rate)  # a minute at this rate
    watch = DiskWatch("s.mcap", free_space=disk)
    signals, _, _ = record(watch, disk, rate, 40.0)
    lows = [t for s, t in signals if s is DiskSignal.LOW]
    assert len(lows) == 1
    # above the reserve (2 s of data at this rate), 30 s fit when 28 s of the 60 s were written
    reserve_s = watch.reserve_bytes / rate
    assert lows[0] == pytest.approx(60 - LOW_S - reserve_s, abs=0.2)
    assert DiskSignal.STOP not in {s for s, _ in signals}


def test_disk_low_rearms_when_space_is_freed_and_fires_again():
    rate = 100 * MB
    disk = Disk(40 * rate)
    watch = DiskWatch("s.mcap", free_space=disk)
    first, written, t = record(watch, disk, rate, 15.0)
    assert [s for s, _ in first] == [DiskSignal.LOW]
    disk.free += 100 * rate  # another recording deleted
    freed, written, t = record(watch, disk, rate, 1.0, written=written, t=t)
    assert freed == []
    again, _, _ = record(watch, disk, rate, 100.0, written=written, t=t)
    assert [s for s, _ in again][:1] == [DiskSignal.LOW]


def test_stop_comes_while_the_reserve_still_holds_the_chunk_the_index_and_2_s_of_data():
    rate = 100 * MB
    disk = Disk(10 * rate)
    watch = DiskWatch("s.mcap", free_space=disk)
    signals, _, _ = record(watch, disk, rate, 10.0)
    stops = [t for s, t in signals if s is DiskSignal.STOP]
    assert stops, "no stop before the disk was full"
    reserve = max(RESERVE_MIN_BYTES, 2 * CHUNK_BYTES, 2.0 * rate)
    assert watch.reserve_bytes == pytest.approx(reserve, rel=0.02)
    free_at_stop = 10 * rate - rate * stops[0]
    assert reserve - rate * 0.05 <= free_at_stop <= reserve + rate * 0.3  # within a poll period of the reserve
    assert disk.free > 0


def test_a_slow_recording_keeps_the_fixed_reserve():
    disk = Disk(200 * MiB)
    watch = DiskWatch("s.mcap", free_space=disk, chunk_bytes=48 * MiB)
    record(watch, disk, 1 * MB, 2.0)
    assert watch.reserve_bytes == 96 * MiB  # two 48 MiB chunks, more than 64 MiB or 2 s at 1 MB/s


def test_before_a_rate_is_measured_the_expected_rate_is_assumed():
    disk = Disk(50 * 100 * MB)
    watch = DiskWatch("s.mcap", free_space=disk, expected_rate_bytes_s=200 * MB)
    assert watch.update(0, 0.0) is DiskSignal.LOW  # 50 s at 100 MB/s, but 25 s at the session's 200 MB/s


def test_the_file_system_is_read_at_most_every_quarter_second():
    rate = 10 * MB
    disk = Disk(10**12)
    watch = DiskWatch("s.mcap", free_space=disk)
    record(watch, disk, rate, 10.0, dt=0.01)  # 1000 updates
    assert 38 <= disk.reads <= 41
    assert watch.free_bytes == disk.free  # between readings, what was written is counted


def test_an_idle_recording_has_all_the_time_in_the_world():
    disk = Disk(RESERVE_MIN_BYTES + 1)
    watch = DiskWatch("s.mcap", free_space=disk)
    assert watch.update(0, 0.0) is None and watch.update(0, 1.0) is None
    assert watch.seconds_left == math.inf and "no data being written" in watch.describe()


def test_expected_recording_size_is_the_channel_data_and_a_little_more():
    quick = parse_config(builtin_config_path("quick").read_text())
    raw = derived_figures(quick)["session_bytes"]
    total = expected_recording_bytes(quick)
    assert raw < total < 1.5 * raw
    assert expected_recording_bytes(quick, 3) < total
    without = parse_config(builtin_config_path("quick").read_text().replace("[processing]\n", "[processing]\nenabled = false\n"))
    assert raw < expected_recording_bytes(without) < total


def too_big_for(tmp_path):
    """quick.toml at a PRF the link streams (so any length is a valid session), with
    enough volumes that its recording exceeds the real free space at ``tmp_path``."""
    text = builtin_config_path("quick").read_text().replace("prf_hz = 3000.0", "prf_hz = 500.0")
    one = parse_config(text.replace("volumes = 6", "volumes = 1"))
    volumes = math.ceil(1.1 * free_bytes(tmp_path) / expected_recording_bytes(one)) + 10
    path = tmp_path / "huge.toml"
    path.write_text(text.replace("volumes = 6", f"volumes = {volumes}"))
    parse_config(path.read_text())  # otherwise a valid session
    return path


def test_validate_refuses_a_session_larger_than_the_free_space_with_exit_2(tmp_path, capsys):
    config = too_big_for(tmp_path)
    out = tmp_path / "sessions"
    assert main(["validate", str(config), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and str(out) in err[0]
    assert err[0].count(" GB") + err[0].count(" TB") >= 2  # the session's size and the free space
    assert "expected recording" in captured.out and "free space" in captured.out


def test_validate_prints_the_expected_size_and_the_free_space(tmp_path, capsys):
    assert main(["validate", str(builtin_config_path("quick")), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "expected recording        11 MB (9.83 MB channel data" in out and f"at {tmp_path}" in out


def test_acquire_refuses_before_rendering_a_session_that_cannot_fit(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ULAOP_CACHE", str(tmp_path / "cache"))
    config = too_big_for(tmp_path)
    assert main(["acquire", str(config), "--out", str(tmp_path / "s.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and str(tmp_path / "s.mcap") in err[0]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "s.mcap").exists()
