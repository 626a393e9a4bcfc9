"""The live view through a real WebSocket client speaking the Foxglove protocol.

A recorded quick session (processed live, so it holds volumes, motion and events) is
replayed into ``ulaop view``; a ``websockets`` client connects as Foxglove does
(subprotocol ``foxglove.sdk.v1``), finds every ``/viz`` topic advertised, subscribes,
and must receive exactly the ``/viz`` messages the recorder wrote for the same frames.
"""

from __future__ import annotations

import json
import struct
import subprocess
import time

from websockets.sync import client as websockets_sync

from recordings.mcap_io import iter_frames
from recordings.viz import LOG, MIP_XY, POSE, VIZ_TOPICS
from tests.nodes import free_endpoint, session_config, ulaop

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks (the successor of foxglove.websocket.v1)
MESSAGE_DATA = 0x01  # server -> client binary opcode: u32 subscription id, u64 log time, payload


def test_a_foxglove_client_sees_the_live_views_the_recording_holds(tmp_path, env, session):
    rec = tmp_path / "s.mcap"
    p = ulaop("acquire", str(session_config(tmp_path, session)), "--out", str(rec), "--listen", free_endpoint(), env=env)
    assert p.wait(timeout=180) == 0, p.stderr
    recorded: dict[str, list[bytes]] = {}
    for m in iter_frames(rec):
        if m.topic in (MIP_XY, POSE, LOG):
            recorded.setdefault(m.topic, []).append(bytes(m.data))
    assert recorded.get(MIP_XY) and recorded.get(POSE)

    ep = free_endpoint()
    view = ulaop("view", "--session", session, "--port", "0", "--listen", ep, env=env)
    try:
        port = int(view.wait_for_line(r"ws://127\.0\.0\.1:(\d+)", 60).group(1))
        with websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=30) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            channels = {}
            deadline = time.monotonic() + 30
            while set(channels) < set(VIZ_TOPICS) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=30))
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            assert set(VIZ_TOPICS) <= set(channels), sorted(channels)
            assert channels[MIP_XY]["schemaName"] == "foxglove.RawImage" and channels[MIP_XY]["encoding"] == "protobuf"
            wanted = {1: MIP_XY, 2: POSE, 3: LOG}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": k, "channelId": channels[t]["id"]} for k, t in wanted.items()]}))
            # The server takes a client's requests in order and answers this one (it has no
            # parameters capability) with a status: once that is back, so is the subscription.
            ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": "after-subscribe"}))
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                msg = ws.recv(timeout=30)
                if isinstance(msg, str) and json.loads(msg)["op"] == "status":
                    break
            else:
                raise AssertionError("the view server did not answer the request sent after the subscription")

            replay = ulaop("replay", str(rec), "--rate", "1", "--connect", ep, env=env)
            assert replay.wait(timeout=120) == 0, replay.stderr
            got: dict[str, list[bytes]] = {}

            def complete() -> bool:  # the view's own events come too: counted per topic, not in all
                return all(len(got.get(t, [])) >= len(recorded[t]) for t in (MIP_XY, POSE)) and set(recorded.get(LOG, [])) <= set(got.get(LOG, []))

            deadline = time.monotonic() + 30
            while not complete() and time.monotonic() < deadline:
                try:
                    msg = ws.recv(timeout=5)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes) and msg[0] == MESSAGE_DATA:
                    sub_id, _log_time = struct.unpack_from("<IQ", msg, 1)
                    got.setdefault(wanted[sub_id], []).append(msg[13:])
        for topic in (MIP_XY, POSE):
            assert got.get(topic) == recorded[topic], topic  # byte for byte, in order
        # events: the view's own and the replayed ones may interleave; every recorded one came
        assert set(recorded.get(LOG, [])) <= set(got.get(LOG, []))
    finally:
        view.send_signal(2)
        try:
            view.wait(timeout=30)
        except subprocess.TimeoutExpired:
            view.kill()
    assert view.returncode == 0


def test_acquire_with_view_serves_the_session_and_ends_cleanly(tmp_path, env, session):
    p = ulaop("acquire", str(session_config(tmp_path, session)), "--out", str(tmp_path / "v.mcap"), "--view", "0", "--listen", free_endpoint(), env=env)
    stdout, stderr = p.communicate(timeout=180)
    assert p.returncode == 0, stderr
    assert f"view of session {session!r}: ws://127.0.0.1:" in stdout
