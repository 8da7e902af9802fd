"""deploy/zenoh/*.json5: every profile loads in Zenoh (which rejects unknown keys), keeps multicast
scouting off and only loopback endpoints in the committed defaults, and a router and a client (and
a peer) built from the files talk to each other over loopback."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[2]
PROFILES = sorted((ROOT / "deploy" / "zenoh").glob("*.json5"))
WAIT_S = 3.0  # s, bound on each wait for a delivery over loopback (typically a few ms)


def _get(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def _endpoints(config: zenoh.Config, section: str) -> list[str]:
    value = _get(config, f"{section}/endpoints")
    if isinstance(value, dict):  # Zenoh's mode-dependent form {"router": [...], "peer": [...]}
        return [e for v in value.values() for e in v]
    return list(value)


def _host(endpoint: str) -> str:
    """tcp/127.0.0.1:7447 -> 127.0.0.1; tcp/[::1]:7447 -> ::1 (metadata after ? or # dropped)."""
    address = endpoint.partition("/")[2]
    address = address.split("?")[0].split("#")[0]
    host = address.rsplit(":", 1)[0]
    return host.strip("[]")


def _is_loopback(endpoint: str) -> bool:
    host = _host(endpoint)
    return host == "localhost" or host == "::1" or host.startswith("127.")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _load(name: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / name))


def test_the_three_profiles_are_there() -> None:
    assert {p.name for p in PROFILES} >= {"router.json5", "peer.json5", "client.json5"}


def test_loopback_helpers() -> None:
    assert _is_loopback("tcp/127.0.0.1:7447") and _is_loopback("tcp/[::1]:7447")
    assert not _is_loopback("tcp/10.0.0.1:7447") and not _is_loopback("tcp/0.0.0.0:7447")
    assert not _is_loopback("tcp/[::]:7447")


def test_zenoh_rejects_an_unknown_key() -> None:
    # the validation the profiles rely on: a misspelt key fails at load time
    with pytest.raises(zenoh.ZError, match="unknown field"):
        zenoh.Config.from_json5("{scouting: {multicast: {enabld: false}}}")


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.name)
def test_profile_loads_without_multicast_and_on_loopback_only(path: Path) -> None:
    config = zenoh.Config.from_file(str(path))
    assert _get(config, "scouting/multicast/enabled") is False
    listen, connect = _endpoints(config, "listen"), _endpoints(config, "connect")
    assert listen or connect, "every endpoint is written out"
    for endpoint in listen + connect:
        assert _is_loopback(endpoint), f"{path.name}: {endpoint} is not loopback"


def test_each_profile_has_its_role() -> None:
    router, client, peer = _load("router.json5"), _load("client.json5"), _load("peer.json5")
    assert _get(router, "mode") == "router"
    assert _endpoints(router, "listen") == ["tcp/127.0.0.1:7447"]
    assert _endpoints(router, "connect") == []
    assert _get(client, "mode") == "client"
    assert _endpoints(client, "connect") == ["tcp/127.0.0.1:7447"]
    assert _endpoints(client, "listen") == []
    assert _get(client, "transport/link/tx/lease") == 1000  # ms: a frozen role is seen within ~1 s
    assert _get(peer, "mode") == "peer"
    assert _endpoints(peer, "connect") == ["tcp/127.0.0.1:7447"]
    assert _get(peer, "transport/link/tx/lease") == 1000


def test_router_client_and_peer_from_the_files_talk_over_loopback() -> None:
    # the committed port 7447 may be taken on this machine: same files, a free port instead
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router_conf = _load("router.json5")
    router_conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    client_conf = _load("client.json5")
    client_conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    peer_conf = _load("peer.json5")
    peer_conf.insert_json5("connect/endpoints", json.dumps([endpoint]))

    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def received(n: int) -> bool:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            with lock:
                if len(got) >= n:
                    return True
            time.sleep(0.005)
        return False

    router = client = peer = sub = None
    try:
        router = zenoh.open(router_conf)
        sub = router.declare_subscriber("deploy-test/**", on_sample)
        client = zenoh.open(client_conf)
        peer = zenoh.open(peer_conf)
        token = client.liveliness().declare_token("deploy-test/alive/client")
        time.sleep(0.2)  # declarations reach the router asynchronously
        client.put("deploy-test/from/client", b"c")
        peer.put("deploy-test/from/peer", b"p")
        assert received(2), got
        with lock:
            assert sorted(got) == [("deploy-test/from/client", b"c"), ("deploy-test/from/peer", b"p")]
        alive = [str(r.ok.key_expr) for r in router.liveliness().get("deploy-test/alive/**", timeout=WAIT_S) if r.ok]
        assert alive == ["deploy-test/alive/client"]
        token.undeclare()
    finally:
        # close everything (a session left open with a callback subscriber hangs the interpreter
        # at exit: zenoh-python issue 434)
        if sub is not None:
            sub.undeclare()
        for s in (peer, client, router):
            if s is not None:
                s.close()


def test_the_secure_router_profile_is_the_one_the_launcher_builds():
    """deploy/secure/router.json5 documents the policy camless/secure.py applies: the two must not drift."""
    import re

    from camless.app.secure import access_control

    text = (Path(__file__).resolve().parents[2] / "deploy" / "secure" / "router.json5").read_text()
    body = json.loads(re.sub(r"^\s*//.*$", "", text, flags=re.M))
    assert body["access_control"] == access_control()
    assert body["access_control"]["default_permission"] == "deny"
