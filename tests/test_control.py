"""The driver node's command path: every command checked, a bad one answered, never obeyed."""

from __future__ import annotations

import json
import time

import pytest

from acquisition.nodes.control import MAX_COMMAND_BYTES, CommandError, DriverControl, encode_command, parse_command, parse_reply
from acquisition.runtime.network import open_session
from acquisition.runtime.node import Node
from acquisition.runtime.status import DriverCounters
from drivers.sim.backend import simulated_units
from recordings import topics
from tests.nodes import free_endpoint

VOLUMES = 6


@pytest.mark.parametrize(
    "data, why",
    [
        (b"\xff\xfe", "not a JSON command"),
        (b"hold", "not a JSON command"),
        (b'["hold"]', "a JSON object, not list"),
        (b'{"command": "fire"}', "'fire' is not one of"),
        (b'{"command": "__import__(\'os\')"}', "is not one of"),
        (b'{"volume": 2}', "None is not one of"),
        (b'{"command": "hold", "volume": 2}', "hold: unknown field(s) ['volume']"),
        (b'{"command": "rearm"}', "rearm: volume: an integer from 0 to 6, not None"),
        (b'{"command": "rearm", "volume": true}', "not True"),
        (b'{"command": "rearm", "volume": 2.0}', "not 2.0"),
        (b'{"command": "rearm", "volume": -1}', "not -1"),
        (b'{"command": "rearm", "volume": 7}', "not 7"),
        (b'{"command": "resume", "run": 3}', "resume: run: a string, not int"),
        (b'{"command": "hold", "pad": "' + b"x" * MAX_COMMAND_BYTES + b'"}', "bytes (at most 1024)"),
    ],
)
def test_a_malformed_command_is_refused_naming_what_is_wrong(data, why):
    with pytest.raises(CommandError) as info:
        parse_command(data, VOLUMES)
    assert why in str(info.value)


def test_the_commands_round_trip():
    assert parse_command(encode_command("hold"), VOLUMES).name == "hold"
    rearm = parse_command(encode_command("rearm", 3, run="r1"), VOLUMES)
    assert (rearm.name, rearm.volume, rearm.run) == ("rearm", 3, "r1")
    assert parse_command(encode_command("rearm", VOLUMES), VOLUMES).volume == VOLUMES  # the end of the run
    with pytest.raises(CommandError, match="not a reply"):
        parse_reply(b'{"ok": "yes"}')


def _ask(z, control: DriverControl, key: str, data: bytes) -> dict:
    """Send a query; answer it from this thread, as the driver's streaming loop does."""
    replies = z.get(key, payload=data, timeout=5.0)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        control.serve()
        reply = replies.try_recv()
        if reply is not None:
            return parse_reply(reply.ok.payload.to_bytes())
        time.sleep(0.002)
    raise AssertionError(f"no reply to {data!r}")


def test_a_driver_answers_a_bad_command_with_an_error_and_obeys_a_good_one(quick_config, quick_rendered):
    cfg = quick_config
    units = simulated_units(cfg.units, quick_rendered, cfg.sequence.prf_hz, "fast")
    for u in cfg.units:
        units[u.name].configure(u, cfg.sequence, cfg.probe, cfg.volumes)
    for name in ("B", "A"):
        units[name].arm()
    for name in ("B", "A"):
        units[name].start()
    with open_session([free_endpoint()]) as z:
        node = Node(z, "control-test", "driver-A", counters=DriverCounters())
        control = DriverControl(node, units["A"], cfg.unit("A"), cfg.sequence, cfg.volumes, "stream")
        key = topics.control("control-test", "driver-A")
        try:
            bad = _ask(z, control, key, b"\x00garbage")
            assert bad["ok"] is False and bad["error"].startswith("not a JSON command")
            bad = _ask(z, control, key, json.dumps({"command": "rearm", "volume": 1}).encode())
            assert bad["ok"] is False and "unit A: cannot rearm: only a slave does" in bad["error"]
            units["A"].read_block(1.0)
            assert _ask(z, control, key, encode_command("hold")) == {"ok": True, "volume": 0}
            assert units["A"].read_block(0.05) is None  # held
            assert _ask(z, control, key, encode_command("resume")) == {"ok": True}
            assert [units["A"].read_block(1.0).volume for _ in range(cfg.volumes - 1)] == list(range(1, cfg.volumes))
            assert node.counters.refused_commands == 2
        finally:
            control.close()
            node.close()
            for unit in units.values():
                unit.close()
