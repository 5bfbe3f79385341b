"""SimMocap: poses from a vehicle that simulates motion capture, dated by an explicit latency."""

from __future__ import annotations

import numpy as np

from companion.mocap.base import MocapSource
from companion.mocap.sources import SimMocap, VehicleMocap, ZenohMocap


class Measured:
    """A vehicle whose simulated mocap reads (100 s, p, v)."""

    def measure(self):
        return 100.0, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, 0.0])


def test_sim_mocap_dates_each_pose_by_the_latency_it_is_given():
    pose = SimMocap(Measured(), clock=lambda: 100.5, latency=0.02).latest()
    assert pose.meas_time == 100.0 - 0.02 and pose.recv_time == 100.5
    assert np.allclose(pose.position, [1.0, 2.0, 3.0]) and np.allclose(pose.velocity, [0.1, 0.0, 0.0])
    assert SimMocap(Measured(), clock=lambda: 100.5).latest().meas_time == 100.0  # default: no latency


def test_sim_mocap_faults_lose_and_recover_the_rigid_body():
    m = SimMocap(Measured())
    assert set(m.faults) == {"mocap_off", "mocap_on"}
    m.faults["mocap_off"]()
    assert m.latest() is None
    m.faults["mocap_on"]()
    assert m.latest() is not None


def test_real_mocap_sources_inject_no_faults():
    assert dict(VehicleMocap(vehicle=None).faults) == {}
    assert ZenohMocap.faults is MocapSource.faults  # the base's default: none
