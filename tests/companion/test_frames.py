"""Frame conversions to ENU."""

import numpy as np
import pytest

from companion import frames


def test_ned_to_enu_swaps_north_east_and_flips_down():
    np.testing.assert_allclose(frames.position_to_enu([1.0, 2.0, -3.0], frames.NED), [2.0, 1.0, 3.0])


def test_enu_to_ned_is_its_own_inverse():
    p = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(frames.enu_to_ned(frames.enu_to_ned(p)), p)


def test_optitrack_y_up_maps_up_to_z():
    # Motive Y-up with +X east: a marker 2 m up and 1 m towards -Z (north)
    np.testing.assert_allclose(frames.position_to_enu([0.5, 2.0, -1.0], frames.OPTITRACK_YUP), [0.5, 1.0, 2.0])


@pytest.mark.parametrize("frame", [frames.ENU, frames.NED, frames.OPTITRACK_YUP])
def test_quaternion_conversion_matches_the_rotation_matrix(frame):
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q_enu = frames.quaternion_to_enu(q, frame)
    R = frames.rotation_to_enu(frame) @ frames.quat_to_matrix(q)
    np.testing.assert_allclose(frames.quat_to_matrix(q_enu), R, atol=1e-12)


def test_rotations_are_proper():
    for f in (frames.ENU, frames.NED, frames.OPTITRACK_YUP):
        assert np.linalg.det(frames.rotation_to_enu(f)) == pytest.approx(1.0)


def test_unknown_frame_is_named():
    with pytest.raises(ValueError, match="unknown frame 'xyz'"):
        frames.position_to_enu([0, 0, 0], "xyz")
