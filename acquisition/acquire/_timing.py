"""The orchestrator's waits and limits, in one place."""

from acquisition.runtime.vocabulary import EventCode, NodeState

STARTUP_TIMEOUT_S = 60.0
# The processing node and the view are best effort: they skip volumes, the recording must
# not wait for them. On a host with few cores they run this much nicer than the rest.
CONSUMER_NICE = 10
STARTUP_MARGIN_S = 20.0  # a consumer may wait STARTUP_TIMEOUT_S for the recorder's link, then starts: wait that much longer for it
DRAIN_TIMEOUT_S = 60.0  # after the drivers finish, how long the recorder may take to catch up
PROCESSING_FINISH_S = 600.0  # for the processing node's queued volumes and last ensemble
FAILED_FINISH_S = 5.0  # after a failure, what a node still finishing gets before it is stopped
GONE_SETTLE_S = 0.5  # well inside the 2 s in which a lost unit must be reported
RECORDER_STALE_END_S = 30.0  # a recorder silent this long ends the session
RECORDER_QUIET_S = 3.0  # at the end, a recorder taking nothing new this long is done
PEER_WAIT_S = 0.5  # for a first link to another peer, before asking who is alive (loopback hub)
PEER_SETTLE_S = 0.5  # then for gossip to link the peers it knows
PEER_WAIT_MAX_S = 5.0  # ... and with --connect peers given, which must answer: a loaded host links slowly
LIVE_QUERY_S = 1.0
OPTIONAL_NODES = {"processing": EventCode.PROCESSING_LOST, "view": EventCode.VIEW_LOST}  # their loss is reported (this code), the session goes on
FINAL_STATES = (NodeState.STOPPED, NodeState.INTERRUPTED, NodeState.FAILED, NodeState.FAULT)  # a node's state in its last status
FINAL_STATUS_WAIT_S = 2.0  # for the drivers' last status, before the summary counts their blocks
