"""Real daemon processes on real zenoh (a router process on loopback), driven like an operator would."""

import asyncio
import signal
import socket
import time

import numpy as np
import pytest

from companion import keys, security, wire
from companion.ctl import start_epoch
from companion.record import read_record
from companion.transport.zenoh_transport import for_swarm
from sim_harness.swarm import Swarm, mission, subset, to_formation
from tests.companion.daemon_harness import make_config

F = wire.FlightMode


@pytest.fixture
def swarm_of(tmp_path):
    made = []

    def make(n, **safety):
        s = Swarm(subset(make_config(**safety), n), tmp_path / f"swarm{len(made)}")
        made.append(s)
        return s
    yield make
    for s in made:
        s.close()


def run(coro, timeout=120):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def _log(swarm, i):
    return (swarm.out / f"agent{i}.log").read_text()


def test_two_daemons_exchange_states_over_zenoh(swarm_of):
    s = swarm_of(2)
    s.start()

    def steady(v) -> bool:  # the statistics are a window of recent samples: past the start-up's CPU burst
        return (len(v.health) == 2 and all(len(h.edges) == 1 for h, _ in v.health.values())
                and all(h.edges[0].mean_ms > 0 and h.edges[0].loss < 0.05 for h, _ in v.health.values()))

    async def go():
        view = await s.wait_for(steady, 30)
        for i, (h, _) in view.health.items():
            (edge,) = h.edges
            assert edge.neighbour == 3 - i
            assert edge.mean_ms > 0  # measured (loopback: about a millisecond; that number is benchmarks')
            assert edge.loss < 0.05
    run(go())


@pytest.mark.slow
def test_four_daemons_fly_the_mission_over_zenoh_and_leave_records(swarm_of):
    s = swarm_of(4)
    s.start()
    info = run(mission(s, 5.0, lead=1.0))
    s.signal_all(signal.SIGTERM)
    assert s.wait_exit(20) == {1: 0, 2: 0, 3: 0, 4: 0}
    recs = [read_record(p) for p in s.records()]
    assert len(recs) == 4
    from companion.plot import formation_error

    k, t, df = formation_error(recs)
    df = df[np.isfinite(df)]  # the samples where every agent flew the formation
    assert len(df) > 50
    assert df[-1] < 0.5 * df[0]
    ticks = [tk for tk in recs[0].ticks if tk.get("mode") == "FORMATION" and tk.get("neighbours")]
    used = [n for tk in ticks for n in tk["neighbours"] if n["used"]]
    assert used and all(0 <= n["tau"] <= 3 for n in used)
    assert info["k0"] > 0


class NotifyListener:
    """A real AF_UNIX datagram socket standing in for systemd's, drained by a thread."""

    def __init__(self, path):
        import threading

        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.got: list[str] = []
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop:
            try:
                self.got.append(self.sock.recv(4096).decode())
            except socket.timeout:
                pass

    def close(self) -> str:
        self._stop = True
        self.thread.join(2)
        self.sock.close()
        return "\n".join(self.got)


@pytest.mark.slow
def test_sigterm_in_formation_lands_then_exits_0_and_tells_systemd(swarm_of, tmp_path):
    listener = NotifyListener(tmp_path / "notify.sock")
    s = swarm_of(1)
    s.env["NOTIFY_SOCKET"] = listener.path
    s.start()

    async def go():
        await to_formation(s, lead=1.0)
        await asyncio.sleep(1.5)
    run(go())
    s.signal_all(signal.SIGTERM)
    assert s.wait_exit(20) == {1: 0}
    log = _log(s, 1)
    assert "FORMATION -> LANDING: Shutdown" in log and "LANDING -> LANDED" in log
    msgs = listener.close()
    assert msgs.startswith("READY=1") and "WATCHDOG=1" in msgs and "STOPPING=1" in msgs
    assert "STATUS=FORMATION" in msgs


@pytest.mark.slow
def test_mocap_stopping_in_a_running_daemon_holds_then_lands(swarm_of):
    s = swarm_of(1)
    s.start()

    async def go():
        await to_formation(s, lead=0.5)
        tr = for_swarm(s.load(), security.GROUND)  # the harness's config: TLS, the ground's certificate
        async with tr:
            await asyncio.sleep(0.5)
            tr.publish(keys.sim_fault(s.cfg.transport.key_prefix or s.cfg.swarm, 1), b"mocap_off")
            await asyncio.sleep(0.5)
    run(go())
    assert s.wait_exit(0.1) == {1: None}  # still running
    deadline = time.time() + 15
    while time.time() < deadline and "FAILSAFE_LAND -> LANDED" not in _log(s, 1):
        time.sleep(0.2)
    log = _log(s, 1)
    assert "FORMATION -> HOLD: MocapLost" in log
    assert "HOLD -> FAILSAFE_LAND: MocapLostLong" in log
    assert "FAILSAFE_LAND -> LANDED" in log


def test_daemon_with_a_bad_config_exits_2_with_one_line(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "swarm.yaml"
    bad.write_text("swarm: x\nT: fast\n")
    r = subprocess.run([sys.executable, "-m", "companion.cli", "--id", "1", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "T" in r.stderr and "Traceback" not in r.stderr


def test_daemon_with_an_unknown_id_exits_2(tmp_path):
    import subprocess
    import sys

    from tests.conftest import EXAMPLES

    r = subprocess.run([sys.executable, "-m", "companion.cli", "--id", "9", "--config",
                        str(EXAMPLES / "paper_section4.yaml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--id 9" in r.stderr




@pytest.mark.slow
def test_ctl_status_and_monitor_show_the_running_swarm(swarm_of):
    import subprocess
    import sys

    s = swarm_of(2)
    s.start()
    run(s.wait_for(lambda v: len(v.states) == 2, 30))
    base = [sys.executable, "-m", "companion.cli", "ctl"]
    r = subprocess.run(base + ["status", "--config", str(s.config_path), "--wait", "2"], capture_output=True,
                       text=True, timeout=60, env={**s.env, "COLUMNS": "160"})
    assert r.returncode == 0, r.stderr
    assert "2/2 agents heard" in r.stdout and "idle" in r.stdout
    r = subprocess.run(base + ["monitor", "--config", str(s.config_path), "--duration", "1.5"], capture_output=True,
                       text=True, timeout=60, env={**s.env, "COLUMNS": "160"})
    assert r.returncode == 0, r.stderr
    assert "agents heard" in r.stdout


def test_ctl_status_exits_1_when_agents_are_missing(swarm_of):
    import subprocess
    import sys

    s = swarm_of(2)
    s.start(ids=[1])
    run(s.wait_for(lambda v: len(v.states) == 1, 30))
    r = subprocess.run([sys.executable, "-m", "companion.cli", "ctl", "status", "--config", str(s.config_path),
                        "--wait", "1.5"], capture_output=True, text=True, timeout=60, env={**s.env, "COLUMNS": "160"})
    assert r.returncode == 1 and "1/2 agents heard" in r.stdout and "not heard" in r.stdout


@pytest.mark.slow
def test_companion_plot_draws_the_papers_figures_from_records(swarm_of, tmp_path):
    import subprocess
    import sys

    s = swarm_of(2)
    s.start()
    run(mission(s, 2.0, lead=0.5))
    s.signal_all(signal.SIGTERM)
    s.wait_exit(20)
    out = tmp_path / "figs"
    r = subprocess.run([sys.executable, "-m", "companion.cli", "plot", *map(str, s.records()), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.glob("*.png")) == ["fig5_positions.png", "fig6_velocity_agent1.png",
                                                         "fig7_input_agent1.png", "fig8_formation_error.png"]


# ---- issue 8: one agent out of formation must not cascade through the swarm


async def _sim_fault(s, i: int, fault: bytes) -> None:
    """Publish a simulated fault for agent i as the ground station does."""
    from companion import security
    from companion.transport.zenoh_transport import for_swarm

    async with for_swarm(s.load(), security.GROUND, connect=s.connect()) as tr:
        await asyncio.sleep(0.3)  # the subscription reaches the router
        tr.publish(keys.sim_fault(s.cfg.transport.key_prefix or s.cfg.swarm, i), fault)
        await asyncio.sleep(0.3)


def _modes(view, ids):
    return {j: F(view.states[j][0].mode) for j in ids if j in view.states}


def _tracks(s) -> dict[int, dict[int, tuple[np.ndarray, str]]]:
    """Per agent, {k: (own position, phase)} from its flight record."""
    out = {}
    for path in s.records():
        rec = read_record(path)
        out[rec.agent_id] = {tk["k"]: (np.array(tk["own"]["p"], dtype=float), tk["mode"]) for tk in rec.ticks
                             if (tk.get("own") or {}).get("p") is not None}
    return out


def _closest(tracks, a: int, b: int, since_k: int, modes_a=None, modes_b=None) -> float:
    """The smallest horizontal distance between agents a and b at one sample k >= since_k (with a's phase in
    modes_a and b's in modes_b, when given)."""
    common = [k for k in set(tracks[a]) & set(tracks[b]) if k >= since_k
              and (modes_a is None or tracks[a][k][1] in modes_a) and (modes_b is None or tracks[b][k][1] in modes_b)]
    return min(float(np.linalg.norm(tracks[a][k][0][:2] - tracks[b][k][0][:2])) for k in common)


_AIRBORNE = ("TAKEOFF", "HOVER", "FORMATION", "HOLD", "LANDING", "FAILSAFE_LAND", "STANDDOWN")


@pytest.mark.slow
def test_an_agent_whose_loop_stalls_into_hold_makes_the_others_hover_without_separation_or_landing(swarm_of):
    # neighbour_timeout well above the 1 s stall: the others hear agent 1 report HOLD (with 0.5 s they hear it
    # fall silent first, which holds them the same way: test_daemon's silent-agent test)
    s = swarm_of(4, neighbour_timeout=2.0)
    s.start()
    others = (2, 3, 4)

    async def go():
        epoch = await to_formation(s, lead=1.0)
        await asyncio.sleep(max(0.0, epoch + 1.0 - time.time()))  # the circle is turning
        t_fault = time.time()
        await _sim_fault(s, 1, b"stall")
        await s.wait_for(lambda v: set(_modes(v, others).values()) == {F.HOVER} and len(_modes(v, others)) == 3, 20)
        # agent 1's own hold ends in its landing (hold_before_land 1 s), where the circle would have carried agent 4
        view = await s.wait_for(lambda v: _modes(v, [1]).get(1) in (F.LANDED, F.IDLE), 30)
        assert set(_modes(view, others).values()) == {F.HOVER}
        return t_fault
    t_fault = run(go())
    s.signal_all(signal.SIGTERM)
    assert s.wait_exit(30) == {1: 0, 2: 0, 3: 0, 4: 0}
    assert "FORMATION -> HOLD: LoopStalled" in _log(s, 1)
    for j in others:
        log = _log(s, j)
        assert "FORMATION -> HOVER: PeerHold(agent=1, detail='HOLD')" in log
        assert "SeparationViolation" not in log and "FAILSAFE_LAND" not in log
    tracks = _tracks(s)
    k_fault = int(t_fault / s.cfg.T)
    closest = min(_closest(tracks, a, b, k_fault, _AIRBORNE, _AIRBORNE) for a in (1, 2, 3) for b in range(a + 1, 5))
    assert closest > 4 * s.cfg.safety.min_separation  # measured 1.2 m; 0.14 m before issue 8 was fixed


@pytest.mark.slow
def test_a_landed_agent_under_the_circle_is_no_obstacle_when_the_formation_starts_again(swarm_of):
    s = swarm_of(4)
    s.start()
    others = (2, 3, 4)

    async def go():
        epoch = await to_formation(s, lead=1.0)
        await asyncio.sleep(max(0.0, epoch + 1.0 - time.time()))
        await s.command(wire.Command.LAND, target=1)  # it lands on its point of the circle; the others hover
        await s.wait_for(lambda v: _modes(v, [1]).get(1) in (F.LANDED, F.IDLE)
                         and set(_modes(v, others).values()) == {F.HOVER} and len(_modes(v, others)) == 3, 30)
        epoch = start_epoch(s.cfg.T, 1.0, time.time())
        await s.command(wire.Command.START, epoch=epoch)
        await s.wait_for(lambda v: set(_modes(v, others).values()) == {F.FORMATION} and len(_modes(v, others)) == 3,
                         20)
        # a quarter turn (pi/2 at omega 0.5 rad/s) brings an agent over every point of the circle; then more
        await asyncio.sleep(max(0.0, epoch + 6.0 - time.time()))
        view = await s.wait_for(lambda v: len(_modes(v, others)) == 3, 10)
        assert set(_modes(view, others).values()) == {F.FORMATION}
        return epoch
    epoch = run(go())
    s.signal_all(signal.SIGTERM)
    assert s.wait_exit(30) == {1: 0, 2: 0, 3: 0, 4: 0}
    for j in others:
        assert "SeparationViolation" not in _log(s, j)
    tracks = _tracks(s)
    k0 = int(round(epoch / s.cfg.T))
    overflown = min(_closest(tracks, j, 1, k0, ("FORMATION",)) for j in others)
    assert overflown < s.cfg.safety.min_separation  # they did fly over it, 0.5 m up


@pytest.mark.slow
def test_the_ground_station_going_away_holds_the_flying_daemons_then_lands_them(swarm_of):
    # 2.5 heartbeats (1 Hz): a timeout of exactly one period held the swarm whenever this loaded test process sent
    # one 50 ms late (a CI run: GroundLost in FORMATION, back in HOVER, and the formation never started again)
    s = swarm_of(2, ground_timeout=2.5, ground_land_after=2.0)
    s.start()  # the harness's ground publishes the ground heartbeat from now on
    run(to_formation(s, lead=0.5))
    s.stop_ground()
    deadline = time.time() + 20
    while time.time() < deadline and not all("FAILSAFE_LAND -> LANDED" in _log(s, i) for i in (1, 2)):
        time.sleep(0.2)
    for i in (1, 2):
        log = _log(s, i)
        assert "no ground heartbeat for 2.5 s" in log
        assert "FORMATION -> HOLD: GroundLost" in log or "HOVER -> HOLD: GroundLost" in log
        assert "HOLD -> FAILSAFE_LAND: HoldTimeout" in log and "FAILSAFE_LAND -> LANDED" in log
