"""zenoh sessions for ulaop nodes: peer mode, no multicast, explicit endpoints.

By default everything stays on loopback: every node connects to the local hub endpoint
``tcp/127.0.0.1:7447`` and listens on it if it is free (the first node up becomes the
hub), else on an ephemeral loopback port. zenoh's gossip then joins the peers directly, so
the hub may leave before the others. ``--listen`` / ``--connect`` (or ``[network]``) give
the endpoints of a multi-host setup instead.

A multi-host setup should also set ``[network]``'s security (``--network FILE`` for nodes
without a session config): zenoh user/password authentication (a peer without a valid
user and password is refused at the link, so it can neither subscribe nor query) and TLS
on ``tls/...`` endpoints, with the lab's CA and each host's certificate.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from acquisition.config import NetworkSettings

HUB = "tcp/127.0.0.1:7447"
BLOCK_WAIT_BEFORE_CLOSE_US = 600_000_000  # 10 minutes
ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")


class NetworkError(ValueError):
    """A bad endpoint, or one that cannot be listened on."""


def _config(listen: list[str], connect: list[str], security: NetworkSettings | None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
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
            return zenoh.open(_config(listen, list(connect), security))
        except zenoh.ZError as exc:
            raise NetworkError(f"cannot open the zenoh session on listen={list(listen)} connect={list(connect)}: {exc}") from None
    try:
        return zenoh.open(_config([HUB], [HUB], security))
    except zenoh.ZError:  # the hub port is taken: another node already is the hub
        return zenoh.open(_config(["tcp/127.0.0.1:0"], [HUB], security))
