"""companion.floor: the floor as a planner sphere, engaged only near it."""

import numpy as np

from companion.floor import FLOOR_ENGAGE_M, FLOOR_SPHERE_RADIUS_M, floor_slot

N1 = 41


def test_far_above_the_floor_takes_no_slot():
    plan = np.zeros((N1, 8))
    plan[:, 2] = 1.0
    assert floor_slot(0.3, np.array([0.0, 0.0, 1.0]), plan, N1) is None


def test_a_plan_that_dives_engages_the_floor_under_each_predicted_position():
    plan = np.zeros((N1, 8))
    plan[:, 0] = np.linspace(0.0, 1.0, N1)  # moving north
    plan[:, 2] = np.linspace(1.0, 0.2, N1)  # and down, through the floor
    out = floor_slot(0.3, np.array([0.0, 0.0, 1.0]), plan, N1)
    assert out is not None
    centres, clearance = out
    assert centres.shape == (N1, 3) and clearance.shape == (N1,)
    # the sphere's top is the floor, under the previous plan shifted one step
    assert np.allclose(centres[:, 2] + clearance, 0.3)
    assert np.allclose(centres[:-1, 0], plan[1:, 0]) and centres[-1, 0] == plan[-1, 0]
    # a point at the floor's height right above a centre is exactly at the clearance
    p = centres[10] + np.array([0.0, 0.0, clearance[10]])
    assert np.isclose(np.linalg.norm(p - centres[10]), clearance[10])
    # and one 1 m aside is within 5 mm of flat
    q = centres[10] + np.array([1.0, 0.0, 0.3 - centres[10, 2]])
    assert abs(np.linalg.norm(q - centres[10]) - FLOOR_SPHERE_RADIUS_M) < 0.005


def test_without_a_plan_the_vehicle_near_the_floor_engages_it():
    near = np.array([0.0, 0.0, 0.3 + 0.5 * FLOOR_ENGAGE_M])
    out = floor_slot(0.3, near, None, N1)
    assert out is not None and np.allclose(out[0][:, :2], 0.0)
    assert floor_slot(0.3, np.array([0.0, 0.0, np.nan]), None, N1) is None
