"""The words the nodes say and match on: event codes with their levels (SPEC section
10.3) and node states (SPEC section 10.1), each written once.

An emitter and a matcher of the same code name the same member, so a renamed code is an
``AttributeError`` at both, never a matcher silently waiting for a string nobody sends.
Members are strings equal to their values and go into JSON as them: frames and
recordings read the same as with the bare strings. docs/spec.md lists every member
(tests/test_spec.py compares them).
"""

from __future__ import annotations

from enum import StrEnum

from recordings.vocabulary import Level


class EventCode(StrEnum):
    """An event's ``code``; ``level``, the one it is raised at."""

    level: Level

    def __new__(cls, value: str, level: Level):
        member = str.__new__(cls, value)
        member._value_ = value
        member.level = level
        return member

    # driver
    NO_SUBSCRIBER = "no_subscriber", Level.WARNING
    BLOCK_CORRUPT = "block_corrupt", Level.WARNING
    BLOCK_MISSING = "block_missing", Level.WARNING
    BLOCK_LATE = "block_late", Level.WARNING
    BLOCKS_LOST = "blocks_lost", Level.WARNING
    MISSED_TRIGGER = "missed_trigger", Level.WARNING  # and processing
    HOLD_EXPIRED = "hold_expired", Level.WARNING
    BURST_VOLUMES_LOST = "burst_volumes_lost", Level.WARNING
    UNIT_LOST = "unit_lost", Level.ERROR  # and acquire
    UNIT_FAULT = "unit_fault", Level.ERROR
    UNIT_ERROR = "unit_error", Level.ERROR
    # realignment (acquire)
    TRIGGER_REALIGNED = "trigger_realigned", Level.WARNING
    REALIGN_FAILED = "realign_failed", Level.WARNING
    # processing
    TRIGGER_MISMATCH = "trigger_mismatch", Level.WARNING
    INCOMPLETE = "incomplete", Level.WARNING
    DUPLICATE = "duplicate", Level.WARNING
    LATE = "late", Level.WARNING
    CLOCK_DRIFT = "clock_drift", Level.WARNING
    CLOCK_OFFSET = "clock_offset", Level.WARNING
    PROCESSING_ERROR = "processing_error", Level.WARNING
    SYNC_SUMMARY = "sync_summary", Level.WARNING
    COMPUTE_BACKEND = "compute_backend", Level.INFO
    # consumers (recorder, processing, view)
    BAD_FRAME = "bad_frame", Level.WARNING
    VIEW_ERROR = "view_error", Level.WARNING
    NO_RECORDER = "no_recorder", Level.WARNING
    # recorder
    FRAMES_LOST = "frames_lost", Level.WARNING
    FRAMES_OUT_OF_ORDER = "frames_out_of_order", Level.WARNING
    DISK_LOW = "disk_low", Level.WARNING
    RECORDER_BEHIND = "recorder_behind", Level.WARNING
    RECORDING_FAILED = "recording_failed", Level.ERROR
    # any node
    NO_SHARED_MEMORY = "no_shared_memory", Level.WARNING
    OTHER_RUN = "other_run", Level.WARNING
    NODE_ERROR = "node_error", Level.ERROR
    # acquire
    NODE_STALE = "node_stale", Level.WARNING
    NODE_RECOVERED = "node_recovered", Level.INFO
    STARTUP = "startup", Level.ERROR
    RECORDER_FAILED = "recorder_failed", Level.ERROR
    RECORDER_LOST = "recorder_lost", Level.ERROR
    RECORDER_STALE = "recorder_stale", Level.ERROR
    PROCESSING_LOST = "processing_lost", Level.ERROR
    VIEW_LOST = "view_lost", Level.ERROR
    PROCESSING_STUCK = "processing_stuck", Level.WARNING
    INTERRUPTED = "interrupted", Level.WARNING


# The problems of pairing the units' blocks (acquisition.session.sync), each counted by
# the processing node under its code (acquisition.runtime.status)
SYNC_PROBLEMS = (
    EventCode.MISSED_TRIGGER,
    EventCode.TRIGGER_MISMATCH,
    EventCode.INCOMPLETE,
    EventCode.DUPLICATE,
    EventCode.LATE,
    EventCode.CLOCK_DRIFT,
    EventCode.CLOCK_OFFSET,
)


class NodeState(StrEnum):
    """A node's ``state`` in its status."""

    STARTING = "starting"
    RUNNING = "running"
    WAITING_FOR_SLAVE = "waiting for slave"  # a master's driver
    RECORDING = "recording"
    REPLAYING = "replaying"
    DRAINING = "draining"  # waiting for its consumers to hold what it sent (SPEC section 9.4)
    STOPPED = "stopped"
    INTERRUPTED = "interrupted"
    CLOSED = "closed"  # a recorder's file
    FAULT = "fault"  # a driver whose unit failed
    FAILED = "failed"  # SPEC section 9.1
