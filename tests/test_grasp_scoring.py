"""Scores and NMS of the antipodal planner, and the world frame from a plane."""

from __future__ import annotations

import numpy as np
import pytest

from stages.grasp.scoring import centrality, combine, friction_score, nms
from stages.grasp.table_plane import frame_from_plane


def test_friction_score_follows_graspnet_grid():
    mu = np.array([0.0, 0.1, 0.1000001, 0.25, 0.5, 0.99, 1.0, 1.2, np.inf])
    np.testing.assert_allclose(friction_score(mu), [1.0, 1.0, 0.9, 0.8, 0.6, 0.1, 0.1, 0.0, 0.0], atol=1e-9)


def test_centrality_and_combine():
    c = centrality(np.array([[10.0, 10.0], [20.0, 10.0], [40.0, 10.0]]), (10.0, 10.0), 20.0)
    np.testing.assert_allclose(c, [1.0, 0.5, 0.0])
    assert combine(np.array([1.0]), np.array([0.0]), np.array([0.5]), (2, 1, 1))[0] == pytest.approx(0.625)


def test_nms_suppresses_near_parallel_grasps_only():
    centres = np.array([[0, 0, 0.5], [0.004, 0, 0.5], [0.004, 0, 0.5], [0.03, 0, 0.5]])
    angles = np.array([0.0, 0.1, np.pi / 2, 0.0])
    scores = np.array([0.9, 0.95, 0.5, 0.1])
    keep = nms(scores, centres, angles, radius=0.01, angle_deg=30, k=10)
    # 1 (best) suppresses 0 (close, parallel); 2 is close but crossed; 3 is far
    assert keep.tolist() == [1, 2, 3]
    assert nms(scores, centres, angles, 0.01, 30, k=2).tolist() == [1, 2]
    # angles are lines: pi - 0.05 is parallel to 0.0
    assert nms(np.array([1.0, 0.5]), centres[:2], np.array([0.0, np.pi - 0.05]), 0.01, 30, 5).tolist() == [0]


def test_frame_from_plane_is_rigid_and_puts_the_plane_at_z0():
    normal = np.array([0.0, -0.5, -1.0])  # a tilted table in front of the camera
    offset = 0.7 * np.linalg.norm(normal)
    world = frame_from_plane(normal, offset)
    rot = world[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    n = normal / np.linalg.norm(normal)
    on_plane = -0.7 * n + np.array([0.1, 0.0, 0.0]) - 0.1 * n[0] * n  # two points of the plane
    for p in (-0.7 * n, on_plane):
        assert (world @ np.append(p, 1))[2] == pytest.approx(0.0, abs=1e-12)
    assert (world @ np.array([0, 0, 0, 1.0]))[2] == pytest.approx(0.7)  # the camera is 0.7 m above
    assert (world @ np.append(-0.5 * n, 1))[2] > 0  # a point between camera and plane is above it
