"""Run real Daemon objects in this process on the memory transport (tests only)."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from companion import keys, security, wire
from companion.config import parse_config_text
from companion.core.formation import sample
from companion.ctl import start_epoch
from companion.daemon import Daemon
from companion.transport.memory import MemoryBus
from companion.vehicle.sim import SimVehicle
from tests.conftest import EXAMPLES



def make_config(**safety):
    """The paper's swarm with a slow circle, the ideal sim vehicle, a low takeoff and short failsafe timers."""
    text = (EXAMPLES / "paper_section4.yaml").read_text()
    for i, init in enumerate(["{p: [0.8, -0.4], v: [-0.1, 0.5]}", "{p: [-0.7, 0.7], v: [0.0, -0.1]}",
                              "{p: [-0.5, -0.8], v: [0.5, 0.0]}", "{p: [0.6, -0.7], v: [0.1, 0.2]}"]):
        text = text.replace(f", initial: {init}", "")
    text = text.replace("omega: 3.14", "omega: 0.5")
    cfg = parse_config_text(text)
    # watchdog 0.5 s: a loaded 2-core CI machine running a whole swarm can pause a process for 0.2 s
    sf = {"mocap_timeout": 0.3, "mocap_land_after": 1.0, "hold_before_land": 1.0, "min_separation": 0.2,
          "watchdog_timeout": 0.5, **safety}
    return cfg.model_copy(update={
        "vehicle": cfg.vehicle.model_copy(update={"plant": "ideal", "takeoff_altitude": 0.5}),
        "safety": cfg.safety.model_copy(update=sf),
        "logging": cfg.logging.model_copy(update={"record": False}),
    })


def with_subscribe(cfg, subscribe: str):
    """``cfg`` with ``transport.subscribe`` set (all / neighbours)."""
    return cfg.model_copy(update={"transport": cfg.transport.model_copy(update={"subscribe": subscribe})})


def loop_clock():
    """The running loop's virtual clock (tests/companion/virtual_time.py), or None on a real loop."""
    return getattr(asyncio.get_running_loop(), "vclock", None)


def now() -> float:
    """The swarm clock of code in the running loop: its virtual clock's time, or ``time.time()``."""
    try:
        vt = loop_clock()
    except RuntimeError:  # no running loop
        vt = None
    return time.time() if vt is None else vt.time()


class Fleet:
    """N daemons + a ground transport on one MemoryBus, in the running loop.

    On a virtual-time loop (``VirtualClock().run(...)``) the daemons, their sim vehicles, the bus and the
    ground all run on its clock: a test of 30 s of flight takes what the CPU needs, and no wall-clock window
    exists. ``now()`` is the fleet's swarm clock either way."""

    def __init__(self, cfg, ids=None, *, bus=None, vehicles=None, recorders=None, transports=None, ground=None):
        """transports / ground: real transports to use instead of the memory bus (real time only)."""
        self.cfg = cfg
        vt = loop_clock()
        self.now, sleep = (vt.time, vt.sleep) if vt is not None else (time.time, time.sleep)
        self.bus = bus or MemoryBus()
        self.bus.clock = self.now
        self.ids = list(ids or range(1, cfg.n + 1))
        self.daemons = {}
        for i in self.ids:
            v = (vehicles or {}).get(i)
            if v is not None and hasattr(v, "clock"):
                v.clock = self.now  # a given sim vehicle flies on the fleet's clock too
            tr = (transports or {}).get(i) or self.bus.transport(f"agent{i}")
            self.daemons[i] = Daemon(cfg, i, transport=tr, vehicle=v, recorder=(recorders or {}).get(i),
                                     clock=self.now, sleep=sleep)
        self.ground = ground or self.bus.transport("ground")
        self.tasks = {}
        self.seq = wire.SeqCounter()
        self.prefix = cfg.transport.key_prefix or cfg.swarm
        self.signer = (security.CommandSigner(security.load_identity(cfg.security.keys, security.GROUND), self.prefix)
                       if cfg.security.enabled else None)

    async def __aenter__(self):
        await self.ground.start()
        for i, d in self.daemons.items():
            self.tasks[i] = asyncio.create_task(d.run())
        await self.until(lambda: all(d.vehicle is not None and d.stats.ticks > 2 for d in self.daemons.values()), 5)
        return self

    async def __aexit__(self, *exc):
        for d in self.daemons.values():
            d.exit_now.set()
        await asyncio.wait_for(asyncio.gather(*self.tasks.values(), return_exceptions=True), 10)
        await self.ground.close()

    def cmd(self, command, sender=0, signer=None, **kw) -> None:
        """signer: a security.CommandSigner (security.enabled configs); default the ground's, if it has one."""
        m = wire.Cmd(sender=sender, seq=self.seq.next(wire.Kind.CMD), send_time=self.now(), command=command, **kw)
        signer = signer or self.signer
        self.ground.publish(keys.cmd(self.prefix), m.encode() if signer is None else signer.sign(m.encode()))

    def fault(self, i: int, name: str) -> None:
        self.ground.publish(keys.sim_fault(self.prefix, i), name.encode())

    def phases(self) -> dict[int, str]:
        return {i: d.sm.phase.name for i, d in self.daemons.items()}

    async def until(self, cond, timeout: float, what: str = "") -> None:
        loop = asyncio.get_running_loop()  # its clock: virtual on a virtual loop
        end = loop.time() + timeout
        while loop.time() < end:
            if cond():
                return
            await asyncio.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what or cond}: phases {self.phases()}")

    async def until_phase(self, name: str, timeout: float = 10.0, ids=None) -> None:
        ids = ids or self.ids
        await self.until(lambda: all(self.daemons[i].sm.phase.name == name for i in ids), timeout, name)

    async def takeoff(self) -> None:
        """Take off, and wait in HOVER for the climb to end: PX4 reports its Hold (HOVER here) up to
        NAV_MC_ALT_RAD short of the height, and climbs on."""
        alt = self.cfg.vehicle.takeoff_altitude
        self.cmd(wire.Command.TAKEOFF, arg=alt)
        await self.until_phase("HOVER", 10)
        await self.until(lambda: all(abs(self.position(d)[2] - d.ctrl.ground_z - alt) < 0.05
                                     for d in self.daemons.values()), 10, "at the take-off height")

    @staticmethod
    def position(d):
        """Where the swarm sees daemon ``d``'s vehicle: its mocap pose (a PX4 local frame is shifted by its
        origin), or the vehicle's own position without one."""
        pose = d.mocap.latest()
        return pose.position if pose is not None else d.vehicle.state().position

    async def start(self, lead: float = 0.5, payload: str = "") -> float:
        epoch = start_epoch(self.cfg.T, lead, self.now())
        self.cmd(wire.Command.START, epoch=epoch, payload=payload)
        await self.until_phase("FORMATION", 5)
        await asyncio.sleep(max(0.0, epoch - self.now()))
        return epoch

    async def formation(self, lead: float = 0.5) -> float:
        """Take off, hover, and start the formation: the common start of most tests."""
        await self.takeoff()
        return await self.start(lead)

    def formation_error(self) -> float:
        """Df of the true vehicle states against h at the current formation sample."""
        d0 = self.daemons[self.ids[0]]
        kappa = d0.clock.k_now() - d0.ctrl.k0
        h = sample(d0.ctrl.formation, [kappa], self.cfg.T)
        total = 0.0
        for i, d in self.daemons.items():
            st = d.vehicle.state()
            pose = d.mocap.latest()  # the swarm-frame position (a PX4 local frame is shifted by its origin)
            p = pose.position if pose is not None else st.position
            v = pose.velocity if pose is not None and pose.velocity is not None else st.velocity
            dim = self.cfg.axes
            m = d.ctrl.slot  # its formation slot (i - 1 unless START assigned slots)
            total += float(np.sum((p[:dim] - h.hp[0, m]) ** 2) + np.sum((v[:dim] - h.hv[0, m]) ** 2))
        return total ** 0.5


def sim_vehicle(cfg, i, **kw) -> SimVehicle:
    from companion.scenario import build

    sc = build(cfg)
    home = np.zeros(3)
    home[:2] = sc.p0[i - 1][:2]
    return SimVehicle(plant="ideal", T=cfg.T, home=home, **kw)
