"""ZenohMocap: MOCAP messages taken as they arrive (on the transport's thread), a flood cut before decoding."""

from __future__ import annotations

import math
import threading

from companion import keys, wire
from companion.mocap.sources import MOCAP_RATE_MAX, ZenohMocap

T0 = 1_767_225_600.0
Q = (1.0, 0.0, 0.0, 0.0)


def _pose(seq: int, t: float) -> bytes:
    return wire.Mocap(sender=2, seq=seq, send_time=t, frame=wire.Frame.ENU, meas_time=t,
                      position=(0.1 * math.cos(t), 0.1 * math.sin(t), 1.0), quaternion=Q).encode()


def _source():
    drops, got = wire.DropCounter(), []
    src = ZenohMocap(None, "sw", 2, drops, clock=lambda: T0, on_pose=got.append)
    return src, drops, got, keys.mocap("sw", 2)


def test_poses_at_a_mocap_systems_rate_all_pass():
    src, drops, got, key = _source()
    for i in range(800):  # 2 s at 400 Hz
        t = T0 + i / 400
        src._on_sample(key, _pose(i, t), t)
    assert src.received == 800 and len(got) == 800 and drops.total == 0
    assert src.latest().meas_time == T0 + 799 / 400


def test_a_flood_on_the_mocap_key_is_cut_before_it_is_decoded():
    src, drops, got, key = _source()
    for i in range(5000):  # 5000 poses within 5 ms
        t = T0 + i * 1e-6
        src._on_sample(key, _pose(i, t), t)
    burst = MOCAP_RATE_MAX * 0.5  # and 5 ms of refill
    assert burst <= src.received <= burst + 6
    assert drops.get("rate_limited") == 5000 - src.received and len(got) == src.received


def test_poses_from_two_threads_are_taken_one_at_a_time():
    src, drops, got, key = _source()
    payloads = [(_pose(i, T0 + i / 200), T0 + i / 200) for i in range(400)]

    def feed(part):
        for data, t in part:
            src._on_sample(key, data, t)

    threads = [threading.Thread(target=feed, args=(payloads[j::2],)) for j in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    times = [p.meas_time for p in got]
    assert times == sorted(times)  # each accepted pose newer than the one before it
    assert src.received + drops.get("out_of_order") == 400
    assert src.latest().meas_time == max(times)
