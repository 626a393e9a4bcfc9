"""A session on a TLS endpoint with user/password authentication (issue 7, security).

The test makes its own certificate authority and host certificate (openssl), a users
file and password files, and runs ``ulaop acquire`` with them in ``[network]``. While it
runs, an observer with the lab's credentials receives the channel data and gets the
config; peers without credentials, with a wrong password, or on plain TCP get nothing.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from acquisition.config import ConfigError, NetworkSettings, builtin_config_path, load_config, parse_config
from acquisition.runtime.network import open_session
from recordings import topics
from recordings.mcap_io import inspect
from tests.nodes import slow_config, ulaop, wait_until

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make the test's certificates")


def make_pki(d: Path) -> dict[str, str]:
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=ulaop test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "host.key", "-out", "host.csr", "-subj", "/CN=localhost")
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "host.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "host.pem", "-days", "2", "-extfile", "san.cnf")
    (d / "users").write_text("lab:correct-horse\n")
    (d / "lab.password").write_text("correct-horse\n")
    (d / "wrong.password").write_text("battery-staple\n")
    return {k: str(d / v) for k, v in (("tls_ca", "ca.pem"), ("tls_certificate", "host.pem"), ("tls_private_key", "host.key"), ("users_file", "users"))}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


class Observer:
    """A zenoh peer that tries to subscribe to the session and to query its config."""

    def __init__(self, endpoint: str, security: NetworkSettings, session: str):
        self.rf = 0
        self.name = session
        self.session = open_session((), [endpoint], security)
        self.sub = self.session.declare_subscriber(topics.rf(session, "*"), self._on_rf)

    def _on_rf(self, sample) -> None:
        self.rf += 1

    def config_answers(self) -> int:
        return sum(1 for r in self.session.get(topics.config(self.name), timeout=2.0) if r.ok is not None)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_only_peers_with_the_labs_credentials_see_the_session(tmp_path, env, session):
    pki = make_pki(tmp_path)
    port = free_port()
    cfg_path = slow_config(tmp_path, session, prf_hz=20.0, volumes=12)  # 3 s of acquisition to observe
    cfg_path.write_text(
        cfg_path.read_text() + f'\n[network]\nlisten = ["tls/127.0.0.1:{port}"]\nuser = "lab"\npassword_file = "{tmp_path / "lab.password"}"\n' + "".join(f'{k} = "{v}"\n' for k, v in pki.items())
    )
    lab = load_config(cfg_path).network
    assert lab.tls and lab.user == "lab"
    acq = ulaop("acquire", str(cfg_path), "--out", str(tmp_path / "secure.mcap"), env=env)
    observers = {}
    try:
        wait_until(lambda: listening(port), 60, f"acquire to listen on port {port}")
        tls = f"tls/127.0.0.1:{port}"
        observers = {
            "lab": Observer(tls, lab, session),
            "no credentials": Observer(tls, NetworkSettings(tls_ca=pki["tls_ca"], tls_certificate=pki["tls_certificate"], tls_private_key=pki["tls_private_key"]), session),
            "wrong password": Observer(tls, NetworkSettings(**{**pki, "user": "lab", "password_file": str(tmp_path / "wrong.password")}), session),
            "plain tcp": Observer(f"tcp/127.0.0.1:{port}", NetworkSettings(), session),
        }
        # while the session runs: the lab's peer gets channel data, then everyone asks for the config
        wait_until(lambda: observers["lab"].rf or acq.poll() is not None, 120, "channel data at the lab's observer")
        answers = {name: o.config_answers() for name, o in observers.items()}
        stdout, stderr = acq.communicate(timeout=300)
        assert acq.returncode == 0, stderr
        assert observers["lab"].rf > 0 and answers["lab"] >= 1
        for name in ("no credentials", "wrong password", "plain tcp"):
            assert observers[name].rf == 0, name
            assert answers[name] == 0, name
    finally:
        for o in observers.values():
            o.close()
        if acq.poll() is None:
            acq.kill()
    info = inspect(tmp_path / "secure.mcap")
    assert not info.cut and info.lost == 0
    for unit in ("A", "B"):  # every block of the session, through TLS and authentication
        rf = info.topics[topics.rf(session, unit)]
        assert rf.messages == 12 and rf.lost == 0


def test_security_keys_are_checked_together(tmp_path):
    base = builtin_config_path("quick").read_text()
    with pytest.raises(ConfigError, match=r"network.user: user, password_file and users_file go together"):
        parse_config(base + '\n[network]\nuser = "lab"\n')
    with pytest.raises(ConfigError, match=r"network.tls_ca: .*no such file"):
        parse_config(base + f'\n[network]\ntls_ca = "{tmp_path / "missing.pem"}"\n')
