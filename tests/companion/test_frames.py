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


def _same_rotation(a, b):
    return np.allclose(frames.quat_to_matrix(a), frames.quat_to_matrix(b), atol=1e-12)


def test_level_vehicle_facing_north_in_ned_is_yaw_90_in_enu():
    s = np.sqrt(0.5)
    assert _same_rotation(frames.quaternion_to_enu([1.0, 0.0, 0.0, 0.0], frames.NED), [s, 0.0, 0.0, s])


def test_level_vehicle_facing_east_in_ned_is_identity_in_enu():
    s = np.sqrt(0.5)
    q_ned_east = [s, 0.0, 0.0, s]  # FRD yaw +90 deg about down: nose east
    assert _same_rotation(frames.quaternion_to_enu(q_ned_east, frames.NED), [1.0, 0.0, 0.0, 0.0])


def test_level_rigid_body_in_optitrack_is_level_in_enu():
    assert _same_rotation(frames.quaternion_to_enu([1.0, 0.0, 0.0, 0.0], frames.OPTITRACK_YUP), [1, 0, 0, 0])


def test_optitrack_yaw_about_its_up_axis_is_yaw_about_enu_up():
    a = 0.7  # rotation about Motive's +Y (up) by a: counter-clockwise seen from above
    q = [np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]
    assert _same_rotation(frames.quaternion_to_enu(q, frames.OPTITRACK_YUP), [np.cos(a / 2), 0, 0, np.sin(a / 2)])


@pytest.mark.parametrize("frame", [frames.ENU, frames.NED, frames.OPTITRACK_YUP])
def test_positions_and_attitudes_convert_consistently(frame):
    """A point fixed on the body maps to the same ENU point either way."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    body_point = np.array([0.3, -0.2, 0.1])  # in the frame's own body convention
    world = frames.quat_to_matrix(q) @ body_point
    to_flu = {frames.ENU: np.eye(3), frames.NED: np.diag([1.0, -1.0, -1.0]),
              frames.OPTITRACK_YUP: frames.rotation_to_enu(frames.OPTITRACK_YUP)}[frame]
    got = frames.quat_to_matrix(frames.quaternion_to_enu(q, frame)) @ (to_flu @ body_point)
    np.testing.assert_allclose(got, frames.position_to_enu(world, frame), atol=1e-12)


def test_rotations_are_proper():
    for f in (frames.ENU, frames.NED, frames.OPTITRACK_YUP):
        assert np.linalg.det(frames.rotation_to_enu(f)) == pytest.approx(1.0)


def test_unknown_frame_is_named():
    with pytest.raises(ValueError, match="unknown frame 'xyz'"):
        frames.position_to_enu([0, 0, 0], "xyz")
