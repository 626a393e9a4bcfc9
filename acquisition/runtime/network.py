"""zenoh sessions for ulaop nodes: peer mode, no multicast, explicit endpoints.

By default everything stays on loopback: every node connects to the local hub endpoint
``tcp/127.0.0.1:7447`` and listens on it if it is free (the first node up becomes the
hub), else on an ephemeral loopback port. zenoh's gossip then joins the peers directly, so
the hub may leave before the others. ``--listen`` / ``--connect`` (or ``[network]``) give
the endpoints of a multi-host setup instead.

Large payloads (channel data, volumes) between processes of one host go through shared
memory that the publishing process allocates itself (:class:`SharedMemory`), never through
zenoh's implicit "transport optimization", which is turned off: that path hands a buffer
back to its publisher once the receiving process has not confirmed it for about 100 ms,
so a consumer stopped or starved that long read later frames in place of the ones it was
sent (duplicated, missing and torn frames, reproduced with SIGSTOP). A buffer of an
explicit pool is reused only when every process holding it has let it go (or died), so a
stalled consumer holds its publisher back instead, as BLOCK congestion control does.

A multi-host setup should also set ``[network]``'s security (``--network FILE`` for nodes
without a session config): zenoh user/password authentication (a peer without a valid
user and password is refused at the link, so it can neither subscribe nor query) and TLS
on ``tls/...`` endpoints, with the lab's CA and each host's certificate.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from pathlib import Path

import zenoh
import zenoh.shm

from acquisition.config import NetworkSettings

HUB = "tcp/127.0.0.1:7447"
SHM_MIN_BYTES = 64 * 1024  # payloads this large go through the publisher's shared memory
SHM_POOL_BYTES = 256 * 2**20  # per publishing process, at most a quarter of /dev/shm's free space
SHM_DIR = "/dev/shm"
BLOCK_WAIT_BEFORE_CLOSE_US = 600_000_000  # 10 minutes
ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")

log = logging.getLogger(__name__)


class NetworkError(ValueError):
    """A bad endpoint, or one that cannot be listened on."""


def _config(listen: list[str], connect: list[str], security: NetworkSettings | None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    # Of two peers that learn of each other by gossip only one (the greater zid) connects:
    # when both do at once, zenoh (1.10, with user/password authentication) may refuse
    # both links and never retry, leaving two nodes of one session deaf to each other
    # (eclipse-zenoh/zenoh#2577; seen here as a processing node without one unit's data).
    c.insert_json5("scouting/gossip/autoconnect_strategy", '{ peer: { to_router: "always", to_peer: "greater-zid" } }')
    c.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")  # see SharedMemory
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    # zenoh closes a link whose BLOCK queue stays full for 5 s (its default), losing what
    # is in flight; a recorder held up by the page cache's writeback can take that long.
    # Here a slow consumer must slow the sources, never cut them off.
    c.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(BLOCK_WAIT_BEFORE_CLOSE_US))
    if security is not None and security.user is not None:
        password = Path(security.password_file).read_text(encoding="utf-8").strip()
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(security.user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(security.users_file))
    if security is not None and security.tls:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(security.tls_ca))
        c.insert_json5("transport/link/tls/listen_certificate", json.dumps(security.tls_certificate))
        c.insert_json5("transport/link/tls/listen_private_key", json.dumps(security.tls_private_key))
    return c


class SharedMemory:
    """This process's pool for large payloads (the module docstring says why explicit).

    Created on the first large payload, sized to SHM_POOL_BYTES or a quarter of the free
    space of /dev/shm (a container's is often 64 MB), and not at all where that is under
    4 frames of the size asked for or the segment cannot be made (a file-size limit, no
    /dev/shm): such payloads then travel as plain bytes (TCP), and ``on_unavailable`` is
    told why, once."""

    def __init__(self, pool_bytes: int = SHM_POOL_BYTES, on_unavailable=None):
        self.pool_bytes = pool_bytes
        self.on_unavailable = on_unavailable
        self._provider: zenoh.shm.ShmProvider | None = None
        self._tried = False
        self._lock = threading.Lock()  # nodes put from several threads

    def payload(self, data) -> bytes | zenoh.ZBytes:
        """``data`` as it should be put: in this pool (one copy) when large, else as is.
        Blocks while the pool is full, until its consumers let buffers go (other threads
        run meanwhile: the wait releases the GIL)."""
        size = len(data)
        if size < SHM_MIN_BYTES or not self._ready(size):
            return data
        buf = self._provider.alloc(size, policy=zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()))
        buf[0:size] = data
        return zenoh.ZBytes(buf)

    def prepare(self, frame_bytes: int) -> None:
        """Make the pool now (about 0.3 s for 256 MiB), not on the first large frame: a
        driver's first blocks and its control answers must not wait on it."""
        if frame_bytes >= SHM_MIN_BYTES:
            self._ready(frame_bytes)

    def _ready(self, size: int) -> bool:
        with self._lock:
            if not self._tried:
                self._tried = True
                try:
                    free = os.statvfs(SHM_DIR)
                    pool = min(self.pool_bytes, free.f_bavail * free.f_frsize // 4)
                except OSError:
                    pool = 0
                why = None
                if pool >= 4 * size:
                    try:
                        self._provider = zenoh.shm.ShmProvider.default_backend(pool)
                        self.pool_bytes = pool
                        log.info("shared-memory pool of %.0f MiB for frames of %.2f MB", pool / 2**20, size / 1e6)
                    except zenoh.ZError as exc:
                        why = f"no {pool / 2**20:.0f} MiB segment in {SHM_DIR} ({exc})"
                else:
                    why = f"{SHM_DIR} has room for less than 4 frames of {size / 1e6:.2f} MB"
                if why and self.on_unavailable is not None:
                    self.on_unavailable(why)
        return self._provider is not None and size <= self.pool_bytes // 4


def received_bytes(payload: zenoh.ZBytes) -> bytes:
    """A received payload as bytes, in one copy. A shared-memory payload is copied out with
    ``bytes(ZShm)``, a single memcpy: ``ZBytes.to_bytes`` zero-fills its new buffer before
    copying into it, a second pass over 3.5 MB of channel data (docs/benchmarks.md,
    "zenoh between processes")."""
    shm = payload.as_shm()
    return bytes(shm) if shm is not None else payload.to_bytes()


def reachable(listen: tuple[str, ...] | list[str]) -> list[str]:
    """Endpoints another process on this host can connect to, for these listen endpoints."""
    return [re.sub(r"/(0\.0\.0\.0|\[::\]):", "/127.0.0.1:", e) for e in listen]


def open_session(listen: tuple[str, ...] | list[str] = (), connect: tuple[str, ...] | list[str] = (), security: NetworkSettings | None = None) -> zenoh.Session:
    """A zenoh session on the given endpoints, or on the loopback hub scheme above, with
    ``security``'s authentication and TLS settings (its endpoints are not used here)."""
    for e in (*listen, *connect):
        if not ENDPOINT.match(e):
            raise NetworkError(f"endpoint {e!r}: expected PROTOCOL/ADDRESS:PORT, e.g. tcp/192.168.1.10:7447")
    if listen or connect:
        # A node given only peers to connect to still listens on loopback, so the peers
        # that gossip its address can reach it directly.
        listen = list(listen) or [("tls" if security is not None and security.tls else "tcp") + "/127.0.0.1:0"]
        try:
            return _opened(_config(listen, list(connect), security), listen, connect)
        except zenoh.ZError as exc:
            raise NetworkError(f"cannot open the zenoh session on listen={list(listen)} connect={list(connect)}: {exc}") from None
    try:
        return _opened(_config([HUB], [HUB], security), [HUB], [HUB])
    except zenoh.ZError:  # the hub port is taken: another node already is the hub
        return _opened(_config(["tcp/127.0.0.1:0"], [HUB], security), ["tcp/127.0.0.1:0"], [HUB])


def _opened(config: zenoh.Config, listen, connect) -> zenoh.Session:
    session = zenoh.open(config)
    log.info("zenoh session %s: listening on %s, connecting to %s", session.zid(), ", ".join(listen), ", ".join(connect) or "nothing")
    return session
