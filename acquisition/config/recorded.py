"""The session a recording belongs to: the config it carries (SPEC section 6), which is
all that reprocessing, the report and the export need besides the file."""

from __future__ import annotations

from pathlib import Path

from acquisition.config import SessionConfig
from recordings import frame
from recordings.mcap_io import iter_frames, read_metadata
from recordings.replay import frame_messages


def recorded_config(path: Path) -> SessionConfig:
    """The session config a recording carries (metadata record, else its config frame)."""
    meta = read_metadata(path)
    if meta.get("config"):
        return SessionConfig.from_dict(meta["config"], source=f"{path} (metadata)")
    for m in frame_messages(iter_frames(path)):
        if m.topic.endswith("/config"):
            return SessionConfig.from_dict(frame.decode(m.data).header["config"], source=f"{path} ({m.topic})")
    raise frame.FrameError(f"{path}: no session config in the recording (neither metadata nor a config frame)", "header")
