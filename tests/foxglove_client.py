"""A Foxglove WebSocket client: what the Foxglove app does with a live view, for tests and
benchmarks of ``ulaop view`` (``acquisition/nodes/view_node.py``).

It speaks the protocol the foxglove-sdk server speaks: subprotocol ``foxglove.sdk.v1``,
the successor of ``foxglove.websocket.v1`` (also offered, for other servers; foxglove-sdk
0.30 answers HTTP 400 to a client that does not offer ``foxglove.sdk.v1``). JSON text
messages carry the server's ``serverInfo``, ``advertise``, ``unadvertise`` and
``status`` and the client's ``subscribe``; each message on a channel comes as a binary
``messageData``::

    opcode 0x01 (u8) | subscription id (u32 LE) | log time (u64 LE, ns) | payload

A test says which topics it wants (:meth:`FoxgloveClient.subscribe`); the client
subscribes to each channel of those topics that is advertised, now or later (a server
advertises a channel when it is created and may create one only when it first logs on
it), and forgets a channel the server unadvertises. Each message then comes out as a
:class:`Message`: its topic, the log time the server gave it, the time this client took
it in, and its payload (:meth:`FoxgloveClient.messages`, :meth:`FoxgloveClient.collect`).

Every wait has a deadline and waits on the socket, never for a fixed time: a server that
does not answer in time is a ``TimeoutError``, one that closes the connection ends
:meth:`~FoxgloveClient.messages` (the end of a session closes its view).
"""

from __future__ import annotations

import itertools
import json
import struct
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # in order of preference
MESSAGE_DATA = 0x01  # server -> client binary opcode
MESSAGE_DATA_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)
CONNECT_RETRY_S = 0.1  # between two refused connections: a server that is still starting


@dataclass(frozen=True)
class Message:
    """One ``messageData`` of a subscribed channel.

    Attributes
    ----------
    topic : the channel's topic.
    log_time_ns : the log time the server sent with it (foxglove-sdk: the ``log_time`` given
        to ``Channel.log``, else the time it was logged), ns since the Unix epoch.
    receive_time_ns : ``time.time_ns()`` when this client took it off the connection (a
        reader that falls behind makes this later than the arrival).
    payload : the message bytes, in the channel's encoding.
    """

    topic: str
    log_time_ns: int
    receive_time_ns: int
    payload: bytes = field(repr=False)  # an image or a voxel grid: keep it out of reprs


class FoxgloveClient:
    """A connection to a Foxglove WebSocket server, open once its ``serverInfo`` is in.

    Parameters
    ----------
    url : ``ws://host:port`` of the server.
    timeout_s : how long to keep trying to connect (a refused connection is retried: the
        server may be starting) and then to wait for ``serverInfo``.

    Attributes
    ----------
    server_info : the server's ``serverInfo`` message.
    subprotocol : the subprotocol the server chose (one of ``SUBPROTOCOLS``).

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(self, url: str, timeout_s: float = 30.0):
        deadline = time.monotonic() + timeout_s
        self.url = url
        self._exit = ExitStack()  # websockets >= 17.1 wants its connection entered as a context
        self.ws = self._exit.enter_context(_connect(url, deadline))
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict = {}
        self._advertised: dict[int, dict] = {}  # channel id -> its advertisement
        self._wanted: set[str] = set()  # topics to subscribe to, whenever they are advertised
        self._subscription: dict[int, int] = {}  # channel id -> our subscription id
        self._topic_of: dict[int, str] = {}  # subscription id -> topic
        self._ids = itertools.count(1)
        self._replies: deque[dict] = deque()  # status and parameterValues, for _sync
        self._inbox: deque[Message] = deque()  # messages that came while waiting for something else
        try:
            self._wait(lambda: self.server_info, deadline, "its serverInfo")
        except BaseException:
            self.close()
            raise

    @property
    def channels(self) -> dict[str, dict]:
        """The channels advertised now, by topic (their ``advertise`` entries: ``id``,
        ``topic``, ``encoding``, ``schemaName``, ``schemaEncoding``, ``schema``)."""
        return {c["topic"]: c for c in self._advertised.values()}

    def wait_for_channels(self, topics: Iterable[str], timeout_s: float = 30.0) -> dict[str, dict]:
        """:attr:`channels`, once every one of ``topics`` is advertised and the server holds
        the subscriptions to those of them that :meth:`subscribe` asked for."""
        topics = set(topics)
        deadline = time.monotonic() + timeout_s
        self._wait(lambda: topics <= set(self.channels), deadline, f"the channels {sorted(topics - set(self.channels))}")
        if topics & self._wanted:
            self._sync(deadline)
        return self.channels

    def wait_until(self, condition: Callable[[], object], timeout_s: float, what: str) -> None:
        """Take in what the server sends (advertisements, messages: kept for
        :meth:`messages`) until ``condition()`` is true; TimeoutError naming ``what``."""
        self._wait(condition, time.monotonic() + timeout_s, what)

    def subscribe(self, topics: Iterable[str], timeout_s: float = 30.0) -> None:
        """Subscribe to every channel of ``topics``: those advertised now, and any that is
        advertised later as soon as its ``advertise`` comes in.

        Returns once the server has taken the subscriptions to the channels advertised now,
        so that everything they log from then on reaches :meth:`messages`: it answers a
        client's requests in order, and a request sent after them is answered (see
        :meth:`_sync`). A channel advertised later is subscribed on its advertisement;
        what it logs before the server has that subscription is not sent.
        """
        self._wanted.update(topics)
        self._subscribe([c for c in self._advertised.values() if c["topic"] in self._wanted and c["id"] not in self._subscription])
        self._sync(time.monotonic() + timeout_s)

    def messages(self, timeout_s: float) -> Iterator[Message]:
        """The messages of the subscribed channels, in arrival order, until ``timeout_s``
        has passed or the server closes the connection (no error for either: a caller
        checks what it got)."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._inbox:
                yield self._inbox.popleft()
            try:
                message = self._step(deadline)
            except (TimeoutError, ConnectionClosed):
                return
            if message is not None:
                yield message

    def collect(self, until: Callable[[list[Message]], bool] | None = None, timeout_s: float = 30.0) -> list[Message]:
        """The messages of :meth:`messages`, until ``until(messages so far)`` is true (checked
        after each), ``timeout_s`` has passed, or the server closes the connection."""
        got: list[Message] = []
        for message in self.messages(timeout_s):
            got.append(message)
            if until is not None and until(got):
                break
        return got

    def close(self) -> None:
        """Close the connection (the WebSocket closing handshake)."""
        self._exit.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ protocol
    def _subscribe(self, channels: list[dict]) -> None:
        if not channels:
            return
        subscriptions = []
        for c in channels:
            sub = next(self._ids)
            self._subscription[c["id"]], self._topic_of[sub] = sub, c["topic"]
            subscriptions.append({"id": sub, "channelId": c["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def _sync(self, deadline: float) -> None:
        """Wait until the server has handled every request sent so far: it answers the
        requests of a client in order, and a ``getParameters`` is always answered, with
        ``parameterValues`` of the same id by a server with the ``parameters`` capability
        and with a ``status`` by one without (foxglove-sdk's default)."""
        token = f"sync-{next(self._ids)}"
        if "parameters" in self.server_info.get("capabilities", []):
            expected = {"op": "parameterValues", "id": token}
        else:
            expected = {"op": "status"}
        self._replies.clear()
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": token}))

        def answered() -> bool:
            while self._replies:
                reply = self._replies.popleft()
                if all(reply.get(k) == v for k, v in expected.items()):
                    return True
            return False

        self._wait(answered, deadline, "the answer to a request sent after the subscription")

    def _wait(self, condition: Callable[[], object], deadline: float, what: str) -> None:
        """Take in what the server sends until ``condition()`` is true; the messages that
        come meanwhile are kept for :meth:`messages`. Raises TimeoutError at the deadline,
        ConnectionClosed if the server closes first."""
        while not condition():
            try:
                message = self._step(deadline)
            except TimeoutError:
                raise TimeoutError(f"{self.url}: timed out waiting for {what}") from None
            if message is not None:
                self._inbox.append(message)

    def _step(self, deadline: float) -> Message | None:
        """Take one WebSocket message off the connection (waiting until ``deadline``): a
        ``messageData`` of one of our subscriptions as a :class:`Message`, anything else
        handled and None. Raises TimeoutError at the deadline and ConnectionClosed."""
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        data = self.ws.recv(timeout=left)
        if isinstance(data, str):
            self._handle(json.loads(data))
            return None
        if len(data) < MESSAGE_DATA_HEADER.size or data[0] != MESSAGE_DATA:
            return None  # another binary opcode (time, service responses, ...): not asked for
        received = time.time_ns()
        _, sub, log_time = MESSAGE_DATA_HEADER.unpack_from(data)
        topic = self._topic_of.get(sub)
        if topic is None:  # a message in flight when its channel was unadvertised
            return None
        return Message(topic, log_time, received, data[MESSAGE_DATA_HEADER.size :])

    def _handle(self, op: dict) -> None:
        kind = op.get("op")
        if kind == "serverInfo":
            self.server_info = op
        elif kind == "advertise":
            new = [c for c in op["channels"] if c["id"] not in self._advertised]
            self._advertised.update({c["id"]: c for c in op["channels"]})
            self._subscribe([c for c in new if c["topic"] in self._wanted])
        elif kind == "unadvertise":
            for channel in op["channelIds"]:  # the server has dropped its subscriptions too
                self._advertised.pop(channel, None)
                sub = self._subscription.pop(channel, None)
                self._topic_of.pop(sub, None)
        elif kind in ("status", "parameterValues"):
            self._replies.append(op)


def _connect(url: str, deadline: float) -> ClientConnection:
    """Open the WebSocket, retrying a refused connection (a server not listening yet) until
    ``deadline``. A server that answers but refuses the handshake fails at once."""
    while True:
        left = deadline - time.monotonic()
        try:
            return connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=max(left, CONNECT_RETRY_S), max_size=None)  # max_size: a voxel grid may pass the 1 MiB default
        except OSError as exc:  # refused, reset, or the opening handshake timed out
            if left <= CONNECT_RETRY_S:
                raise TimeoutError(f"{url}: no Foxglove WebSocket server answered ({type(exc).__name__}: {exc})") from exc
        time.sleep(CONNECT_RETRY_S)
