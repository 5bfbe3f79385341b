"""The swarm PKI, zenoh mutual TLS + access control (real sessions on loopback) and signed commands."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import stat
import time

import pytest
import zenoh

from companion import keys, security, wire
from companion.config import ConfigError, parse_config_text
from companion.transport.base import TransportError
from companion.transport.zenoh_transport import for_swarm
from tests.conftest import EXAMPLES
from tests.ports import free_port

PREFIX = "sec"


def run(coro, timeout: float = 30.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.fixture(scope="module")
def keydir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    security.init_keys(d, [1, 2, 3, 4], prefix=PREFIX)
    return d


def secure_config(keydir, port: int, **security_kw):
    text = (EXAMPLES / "paper_section4.yaml").read_text()
    cfg = parse_config_text(text)
    return cfg.model_copy(update={
        "transport": cfg.transport.model_copy(update={"mode": "client", "connect": [f"tls/127.0.0.1:{port}"],
                                                      "listen": [], "key_prefix": PREFIX}),
        "security": cfg.security.model_copy(update={"enabled": True, "keys": str(keydir), **security_kw}),
    })


@contextlib.contextmanager
def router(keydir, port: int):
    conf = zenoh.Config()
    for k, v in security.router_config(keydir, PREFIX, [1, 2, 3, 4], listen=[f"tls/127.0.0.1:{port}"]).items():
        conf.insert_json5(k, json.dumps(v))
    s = zenoh.open(conf)
    try:
        yield s
    finally:
        s.close()


async def heard(tr, key_expr: str, send, wait: float = 1.5) -> list[tuple[str, bytes]]:
    got: list[tuple[str, bytes]] = []
    tr.subscribe(key_expr, lambda k, p, t: got.append((k, p)))
    await asyncio.sleep(0.5)
    send()
    await asyncio.sleep(wait)
    return got


# ------------------------------------------------------------------ PKI
def test_keys_init_writes_private_keys_readable_by_the_owner_only(tmp_path):
    security.init_keys(tmp_path, [1, 2])
    for name in ("ca", "ground", "router", "mocap-bridge", "drone-1", "drone-2"):
        assert stat.S_IMODE(os.stat(tmp_path / f"{name}.key").st_mode) == 0o600
        assert (tmp_path / f"{name}.pem").is_file()


def test_keys_init_never_overwrites_existing_keys(tmp_path):
    security.init_keys(tmp_path, [1])
    before = (tmp_path / "ground.key").read_bytes()
    with pytest.raises(security.SecurityError, match="never overwritten"):
        security.init_keys(tmp_path, [1, 2])
    assert (tmp_path / "ground.key").read_bytes() == before
    assert not (tmp_path / "drone-2.pem").exists()


def test_an_identity_from_another_swarm_ca_is_refused(tmp_path, keydir):
    other = tmp_path / "other"
    security.init_keys(other, [1])
    (tmp_path / "mixed").mkdir()
    (tmp_path / "mixed" / "ca.pem").write_bytes((keydir / "ca.pem").read_bytes())
    for ext in (".pem", ".key"):
        (tmp_path / "mixed" / f"drone-1{ext}").write_bytes((other / f"drone-1{ext}").read_bytes())
    with pytest.raises(security.SecurityError, match="not issued by this swarm's CA"):
        security.load_identity(tmp_path / "mixed", "drone-1")


def test_a_certificate_under_another_name_is_refused(tmp_path, keydir):
    (tmp_path / "ca.pem").write_bytes((keydir / "ca.pem").read_bytes())
    (tmp_path / "ground.pem").write_bytes((keydir / "drone-1.pem").read_bytes())
    (tmp_path / "ground.key").write_bytes((keydir / "drone-1.key").read_bytes())
    with pytest.raises(security.SecurityError, match="is for 'drone-1', expected 'ground'"):
        security.load_identity(tmp_path, "ground")


def test_a_missing_key_file_is_named(tmp_path):
    with pytest.raises(security.SecurityError, match=r"ca\.pem: no such file"):
        security.load_identity(tmp_path, "drone-1")


# ------------------------------------------------------------------ config
def test_security_needs_tls_endpoints(keydir):
    text = (EXAMPLES / "paper_section4.yaml").read_text() + "\nsecurity: {enabled: true}\n"
    text = text.replace("transport:", "transport:\n  connect: [\"tcp/127.0.0.1:7447\"]", 1) \
        if "transport:" in text else text + "transport: {connect: [\"tcp/127.0.0.1:7447\"]}\n"
    with pytest.raises(ConfigError, match=r"transport\.connect.*needs tls/ endpoints"):
        parse_config_text(text)


def test_relative_keys_resolve_against_the_config_file(tmp_path):
    from companion.config import load_config

    (tmp_path / "swarm.yaml").write_text((EXAMPLES / "paper_section4.yaml").read_text())
    assert load_config(tmp_path / "swarm.yaml").security.keys == str((tmp_path / "keys").resolve())


# ------------------------------------------------------------------ signed commands
def _cmd(command=wire.Command.HOLD) -> bytes:
    return wire.Cmd(sender=0, seq=1, send_time=time.time(), command=command).encode()


def test_a_signed_command_verifies_once_and_its_repeat_is_silent(keydir):
    signed = security.CommandSigner(security.load_identity(keydir, "ground"), PREFIX).sign(_cmd())
    v = security.CommandVerifier(keydir, PREFIX)
    assert v.verify(signed, time.time()) == (signed[:-security.SIGNATURE_TRAILER.size], None)
    assert v.verify(signed, time.time()) == (None, "repeat")


def test_an_unsigned_command_is_refused(keydir):
    assert security.CommandVerifier(keydir, PREFIX).verify(_cmd(), time.time()) == (None, "unsigned")


def test_a_command_signed_by_a_drone_key_is_refused(keydir):
    forged = security.CommandSigner(security.load_identity(keydir, "drone-2"), PREFIX).sign(_cmd(wire.Command.KILL))
    assert security.CommandVerifier(keydir, PREFIX).verify(forged, time.time()) == (None, "bad_signature")


def test_an_older_command_replayed_after_a_newer_one_is_refused(keydir):
    signer = security.CommandSigner(security.load_identity(keydir, "ground"), PREFIX)
    old, new = signer.sign(_cmd(wire.Command.KILL)), signer.sign(_cmd(wire.Command.HOLD))
    v = security.CommandVerifier(keydir, PREFIX)
    assert v.verify(new, time.time())[1] is None
    assert v.verify(old, time.time()) == (None, "replayed")


def test_a_command_recorded_long_ago_is_refused_by_a_fresh_daemon(keydir):
    signer = security.CommandSigner(security.load_identity(keydir, "ground"), PREFIX, clock=lambda: 1_000_000_000)
    old = signer.sign(_cmd(wire.Command.KILL))
    assert security.CommandVerifier(keydir, PREFIX, max_age=2.0).verify(old, 1e9 / 1e9 + 10.0) == (None, "stale")


def test_a_signature_for_another_swarm_prefix_is_refused(keydir):
    signed = security.CommandSigner(security.load_identity(keydir, "ground"), "other").sign(_cmd())
    assert security.CommandVerifier(keydir, PREFIX).verify(signed, time.time()) == (None, "bad_signature")


# ------------------------------------------------------------------ real zenoh, mutual TLS + access control
def test_a_client_without_a_certificate_cannot_connect(keydir):
    from companion.config import TransportConfig
    from companion.transport.zenoh_transport import ZenohTransport

    port = free_port()

    async def go():
        tr = ZenohTransport(TransportConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"]))
        with pytest.raises(TransportError):
            await tr.start()
        await tr.close()

    with router(keydir, port):
        run(go())


def test_a_plain_tcp_client_cannot_connect_to_the_tls_router(keydir):
    from companion.config import TransportConfig
    from companion.transport.zenoh_transport import ZenohTransport

    port = free_port()

    async def go():
        tr = ZenohTransport(TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        with pytest.raises(TransportError):
            await tr.start()
        await tr.close()

    with router(keydir, port):
        run(go())


def test_a_drone_cannot_publish_another_drones_state(keydir):
    port = free_port()
    cfg = secure_config(keydir, port)

    async def go():
        async with for_swarm(cfg, "ground") as ground, for_swarm(cfg, "drone-1") as d1:
            got = await heard(ground, keys.all_states(PREFIX), lambda: (
                d1.publish(keys.state(PREFIX, 2), b"forged"), d1.publish(keys.state(PREFIX, 1), b"own")))
        return got

    with router(keydir, port):
        got = run(go())
    assert got == [(keys.state(PREFIX, 1), b"own")]


def test_a_drone_cannot_publish_a_command(keydir):
    port = free_port()
    cfg = secure_config(keydir, port)

    async def go():
        async with for_swarm(cfg, "drone-2") as d2, for_swarm(cfg, "drone-1") as d1, \
                for_swarm(cfg, "ground") as ground:
            got = await heard(d2, keys.cmd(PREFIX), lambda: (
                d1.publish(keys.cmd(PREFIX), b"forged"), ground.publish(keys.cmd(PREFIX), b"real")))
        return got

    with router(keydir, port):
        got = run(go())
    assert got == [(keys.cmd(PREFIX), b"real")]


def test_only_the_mocap_bridge_publishes_mocap(keydir):
    port = free_port()
    cfg = secure_config(keydir, port)

    async def go():
        async with for_swarm(cfg, "drone-1") as d1, for_swarm(cfg, "drone-2") as d2, \
                for_swarm(cfg, "mocap-bridge") as bridge:
            got = await heard(d1, keys.mocap(PREFIX, 1), lambda: (
                d2.publish(keys.mocap(PREFIX, 1), b"forged"), bridge.publish(keys.mocap(PREFIX, 1), b"pose")))
        return got

    with router(keydir, port):
        got = run(go())
    assert got == [(keys.mocap(PREFIX, 1), b"pose")]


def test_drones_answer_each_others_clock_queries_over_tls(keydir):
    port = free_port()
    cfg = secure_config(keydir, port)

    async def go():
        async with for_swarm(cfg, "drone-1") as d1, for_swarm(cfg, "drone-2") as d2:
            d2.declare_queryable(keys.time(PREFIX, 2), lambda k, p: b"pong")
            await asyncio.sleep(0.5)
            return await d1.query(keys.time(PREFIX, 2), b"ping", 1.0)

    with router(keydir, port):
        assert run(go()) == [(keys.time(PREFIX, 2), b"pong")]


def test_a_drone_cannot_serve_another_drones_clock(keydir):
    port = free_port()
    cfg = secure_config(keydir, port)

    async def go():
        async with for_swarm(cfg, "drone-1") as d1, for_swarm(cfg, "drone-3") as d3:
            d3.declare_queryable(keys.time(PREFIX, 2), lambda k, p: b"impostor")
            await asyncio.sleep(0.5)
            return await d1.query(keys.time(PREFIX, 2), b"ping", 1.0)

    with router(keydir, port):
        assert run(go()) == []


# ------------------------------------------------------------------ the daemon obeys signed commands only
def _fleet_config(keydir):
    from tests.companion.daemon_harness import make_config

    cfg = make_config()
    return cfg.model_copy(update={"security": cfg.security.model_copy(update={"enabled": True,
                                                                             "keys": str(keydir)})})


def test_the_daemon_obeys_a_command_signed_by_the_ground(keydir):
    from tests.companion.daemon_harness import Fleet

    async def go():
        async with Fleet(_fleet_config(keydir), ids=[1]) as f:
            f.cmd(wire.Command.TAKEOFF, arg=0.5)
            await f.until_phase("TAKEOFF", 5)

    run(go())


def test_the_daemon_ignores_an_unsigned_command_and_counts_it(keydir):
    from tests.companion.daemon_harness import Fleet

    async def go():
        async with Fleet(_fleet_config(keydir), ids=[1]) as f:
            f.signer = None
            f.cmd(wire.Command.TAKEOFF, arg=0.5)
            await f.until(lambda: f.daemons[1].drops.get("cmd_unsigned") >= 1, 5)
            assert f.phases()[1] == "CONNECTED"

    run(go())


def test_the_daemon_ignores_a_kill_signed_by_a_drone(keydir):
    from tests.companion.daemon_harness import Fleet

    async def go():
        async with Fleet(_fleet_config(keydir), ids=[1]) as f:
            f.cmd(wire.Command.TAKEOFF, arg=0.5)
            await f.until_phase("HOVER", 15)
            drone = security.CommandSigner(security.load_identity(keydir, "drone-2"), f.prefix)
            f.cmd(wire.Command.KILL, signer=drone)
            await f.until(lambda: f.daemons[1].drops.get("cmd_bad_signature") >= 1, 5)
            assert f.phases()[1] == "HOVER"

    run(go())


def test_a_daemon_without_its_key_refuses_to_start_with_exit_2(tmp_path):
    from companion.daemon import Daemon
    from companion.transport.memory import MemoryBus

    security.init_keys(tmp_path, [1, 2, 3, 4], prefix=PREFIX)
    (tmp_path / "ground.pem").unlink()
    d = Daemon(_fleet_config(tmp_path), 1, transport=MemoryBus().transport("agent1"))
    assert run(d.run()) == 2


def test_the_router_process_runs_the_router_json5_of_keys_init(keydir):
    import subprocess
    import sys

    port = free_port()
    cfg = secure_config(keydir, port)
    p = subprocess.Popen([sys.executable, "-m", "companion.transport.router", "--zenoh-config",
                          str(keydir / "router.json5"), "--listen", f"tls/127.0.0.1:{port}"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "router listening on tls/127.0.0.1" in p.stdout.readline()

        async def go():
            async with for_swarm(cfg, "ground") as ground, for_swarm(cfg, "drone-1") as d1:
                return await heard(ground, keys.all_states(PREFIX), lambda: (
                    d1.publish(keys.state(PREFIX, 2), b"forged"), d1.publish(keys.state(PREFIX, 1), b"own")))

        assert run(go()) == [(keys.state(PREFIX, 1), b"own")]
    finally:
        p.terminate()
        p.wait(10)


def test_the_router_refuses_a_zenoh_config_it_cannot_read(tmp_path):
    import subprocess
    import sys

    (tmp_path / "bad.json5").write_text("{ mode: 'router', listen: ")
    p = subprocess.run([sys.executable, "-m", "companion.transport.router", "--zenoh-config",
                        str(tmp_path / "bad.json5")], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "cannot use" in p.stderr and "Traceback" not in p.stderr


def test_keys_init_on_the_command_line_writes_the_keys_beside_the_config(tmp_path):
    import subprocess
    import sys

    (tmp_path / "swarm.yaml").write_text((EXAMPLES / "paper_section4.yaml").read_text())
    p = subprocess.run([sys.executable, "-m", "companion.cli", "keys", "init", "--config",
                        str(tmp_path / "swarm.yaml")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert {f.name for f in (tmp_path / "keys").iterdir()} >= {"ca.pem", "ground.key", "drone-4.pem", "router.json5"}
    again = subprocess.run([sys.executable, "-m", "companion.cli", "keys", "init", "--config",
                            str(tmp_path / "swarm.yaml")], capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "never overwritten" in again.stderr and "Traceback" not in again.stderr


def test_security_in_peer_mode_without_listen_endpoints_points_at_security_enabled():
    text = (EXAMPLES / "paper_section4.yaml").read_text() + "\nsecurity:\n  enabled: true\n"
    with pytest.raises(ConfigError, match=r"security\.enabled: needs explicit tls/ transport\.listen"):
        parse_config_text(text)


def test_the_secure_router_config_has_the_tick_burst_queues(tmp_path):
    from companion.transport.zenoh_transport import ROUTER_TX_QUEUE

    security.init_keys(tmp_path, [1, 2, 3, 4], prefix=PREFIX)
    conf = security.router_config(tmp_path, PREFIX, [1, 2, 3, 4])
    assert conf["transport"]["link"]["tx"]["queue"] == ROUTER_TX_QUEUE
    z = zenoh.Config.from_json5(json.dumps(conf))  # zenoh takes it (and fills in the rest)
    assert json.loads(z.get_json("transport/link/tx/queue/size/data")) == 16
