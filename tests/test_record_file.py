"""The recording's file, direct and buffered: the same bytes, whole records after a failure."""

from __future__ import annotations

import errno
import os
import subprocess
import sys

import numpy as np
import pytest

from recordings import record_file
from recordings.record_file import BufferedRecordFile, DirectRecordFile, open_record_file


def _direct_or_skip(path) -> DirectRecordFile:
    try:
        return DirectRecordFile(path)
    except OSError as exc:
        if exc.errno == errno.EINVAL:
            pytest.skip(f"{path.parent}: this file system takes no O_DIRECT")
        raise


def _records(seed: int, count: int) -> list[bytes]:
    """Records of sizes from a byte to several staging buffers, as a recorder's chunks are."""
    rng = np.random.default_rng(seed)
    sizes = rng.choice([1, 37, 4096, 65537, 3_538_944, record_file.STAGING_BUFFER + 11], size=count)
    return [rng.integers(0, 256, int(n), dtype=np.uint8).tobytes() for n in sizes]


def test_direct_and_buffered_files_hold_the_same_bytes_across_buffers_flushes_and_syncs(tmp_path):
    records = _records(1, 24)
    files = {"direct": _direct_or_skip(tmp_path / "d.mcap"), "buffered": BufferedRecordFile(tmp_path / "b.mcap")}
    for k, r in enumerate(records):
        for f in files.values():
            f.writev([r[:5], r[5:]] if k % 3 else [r])
            if k % 5 == 4:
                f.flush()  # readable at once, as the writer's flush promises
                assert os.path.getsize(tmp_path / ("d.mcap" if f is files["direct"] else "b.mcap")) == f.tell()
            if k % 7 == 6:
                f.sync(wait=k % 2 == 0)
    for f in files.values():
        f.sync()
        f.close()
    expected = b"".join(records)
    assert (tmp_path / "d.mcap").read_bytes() == expected
    assert (tmp_path / "b.mcap").read_bytes() == expected


def test_open_record_file_writes_direct_to_a_disk_and_buffered_to_a_fifo(tmp_path):
    _direct_or_skip(tmp_path / "probe.mcap").close()
    f = open_record_file(tmp_path / "a.mcap")
    assert isinstance(f, DirectRecordFile)
    f.close()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        f = open_record_file(fifo)
        assert isinstance(f, BufferedRecordFile)
        f.close()
    finally:
        os.close(reader)


_FILL_UNDER_A_LIMIT = """
import sys
from recordings.record_file import DirectRecordFile
from tests.test_record_file import _records
f = DirectRecordFile(sys.argv[1])
ends = []
try:
    for r in _records(2, 40):
        f.write(r)
        ends.append(f.tell())
        f.sync(wait=False)
    f.sync()
except OSError as exc:
    print(exc.errno, *ends)
    f.close()
    sys.exit(0)
sys.exit("no error under the limit")
"""


def test_a_direct_file_cut_by_a_file_size_limit_ends_on_a_whole_record(tmp_path):
    _direct_or_skip(tmp_path / "probe.mcap").close()
    path, limit = tmp_path / "cut.mcap", 40_000_000  # not a multiple of any block
    p = subprocess.run(
        ["prlimit", f"--fsize={limit}", sys.executable, "-c", _FILL_UNDER_A_LIMIT, str(path)], capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)), timeout=120
    )
    assert p.returncode == 0, p.stderr
    code, *ends = map(int, p.stdout.split())
    assert code == errno.EFBIG
    size = path.stat().st_size
    assert 0 < size <= limit and size in ends  # the last whole record under the limit, or one before it
    assert path.read_bytes() == b"".join(_records(2, 40))[:size]
