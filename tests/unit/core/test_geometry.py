"""service.core.geometry: the simulator's camera and the estimator's rig are one model.

A rig placed by `stereo_rig` (the simulator) and the `RigGeometry` of the same pose (the
estimator) must project every world point to the same pixel; a sign slip in either rotation
would show here first.
"""

import numpy as np
import pytest

from service.core.geometry import PinholeCamera, RigGeometry, rig_orientation
from service.sim.render import stereo_rig


@pytest.mark.parametrize("pitch, roll", [(0.0, 0.0), (20.0, 0.0), (35.0, -4.0), (12.5, 7.0), (-5.0, 2.0)])
def test_simulator_camera_and_estimator_rig_project_alike(pitch, roll):
    left, _ = stereo_rig(f_px=293.0, baseline_cm=16.0, camera_height_cm=23.0, pitch_deg=pitch, roll_deg=roll)
    rig = RigGeometry(293.0, left.cx, left.cy, 16.0, 23.0, pitch, roll)
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-80, 80, 200), rng.uniform(30, 400, 200), rng.uniform(0, 40, 200)])
    u_sim, v_sim, z_sim = left.project(points)
    u_est, v_est, z_est = rig.world_to_pixel(points)
    np.testing.assert_allclose(u_est, u_sim, atol=1e-9)
    np.testing.assert_allclose(v_est, v_sim, atol=1e-9)
    np.testing.assert_allclose(z_est, z_sim, atol=1e-9)
    as_camera = rig.camera(320, 240)
    assert isinstance(as_camera, PinholeCamera)
    np.testing.assert_allclose(as_camera.world_to_camera, left.world_to_camera, atol=1e-12)
    np.testing.assert_allclose(as_camera.position_cm, left.position_cm, atol=1e-12)


def test_pitch_tilts_the_optical_axis_down_and_roll_turns_x_towards_y():
    w2c = rig_orientation(pitch_deg=30.0)
    axis_world = w2c.T @ np.array([0.0, 0.0, 1.0])  # the optical axis in the world
    np.testing.assert_allclose(axis_world, [0.0, np.cos(np.radians(30)), -np.sin(np.radians(30))], atol=1e-12)
    rolled = rig_orientation(pitch_deg=0.0, roll_deg=10.0)
    x_world = rolled.T @ np.array([1.0, 0.0, 0.0])
    assert x_world[2] < 0  # camera x turned towards camera y (down in the world)


def test_out_of_range_angles_are_refused():
    with pytest.raises(ValueError, match="pitch_deg"):
        rig_orientation(pitch_deg=95.0)
