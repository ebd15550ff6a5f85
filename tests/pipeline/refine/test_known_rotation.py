"""Tests of pipeline/refine/known_rotation.py: exact positions from exact rotations."""

import itertools

import networkx as nx
import numpy as np

from pipeline.refine.bundle import world_from_cam
from pipeline.refine.known_rotation import solve_known_rotation
from synth.bundle_scene import scene


def test_exact_recovery_up_to_scale_with_the_anchor_at_the_origin():
    problem, truth, K = scene(seed=5)
    R = world_from_cam(truth.yaw_rad, truth.gravity_rad, problem.G)
    rays = np.column_stack([problem.obs_px, np.ones(len(problem.obs_px))]) @ np.linalg.inv(K).T
    sol = solve_known_rotation(
        R, rays, problem.obs_camera, problem.obs_point, len(truth.points), anchor=2
    )
    c_true = truth.position - truth.position[2]
    assert np.array_equal(sol.position[2], np.zeros(3))
    s = np.sum(sol.position * c_true) / np.sum(sol.position**2)
    assert s > 0  # the sign puts the points in front of the cameras
    assert np.abs(s * sol.position - c_true).max() < 1e-7
    assert np.abs(s * sol.points - (truth.points - truth.position[2])).max() < 1e-6
    assert np.all(sol.depth > 0) and sol.residual_px.max() < 1e-6


def test_a_wrong_yaw_shows_in_the_residuals():
    problem, truth, K = scene(seed=6)
    yaw = truth.yaw_rad.copy()
    yaw[4] += np.radians(2.0)
    R = world_from_cam(yaw, truth.gravity_rad, problem.G)
    rays = np.column_stack([problem.obs_px, np.ones(len(problem.obs_px))]) @ np.linalg.inv(K).T
    sol = solve_known_rotation(
        R,
        rays,
        problem.obs_camera,
        problem.obs_point,
        len(truth.points),
        0,
        focal_px=np.full(9, 400.0),
    )
    bad = np.median(sol.residual_px[problem.obs_camera == 4])
    good = np.median(sol.residual_px[problem.obs_camera != 4])
    assert bad > 3.0 * good and bad > 1.0


def _chain(seed):
    """The scene with only 2-view tracks, on the edges of a spanning tree of its cameras
    (the pairs sharing most points): no point ties two links, so each link has a scale
    of its own."""
    problem, truth, K = scene(seed=seed, n_points=1500)
    oc, op = problem.obs_camera, problem.obs_point
    seen = {int(j): set(oc[op == j].tolist()) for j in np.unique(op)}
    g = nx.Graph()
    for cams in seen.values():
        for a, b in itertools.combinations(sorted(cams), 2):
            w = g.get_edge_data(a, b, {"weight": 0})["weight"]
            g.add_edge(a, b, weight=w + 1)
    links = [tuple(sorted(e)) for e in nx.maximum_spanning_tree(g).edges]
    used = dict.fromkeys(links, 0)
    keep = np.zeros(len(oc), bool)
    for j, cams in seen.items():
        on = [e for e in links if set(e) <= cams]
        if on:
            e = min(on, key=used.get)
            used[e] += 1
            keep[(op == j) & np.isin(oc, e)] = True
    R = world_from_cam(truth.yaw_rad, truth.gravity_rad, problem.G)
    px = problem.obs_px[keep]
    rays = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(K).T
    _, pt = np.unique(op[keep], return_inverse=True)
    return R, rays, oc[keep], pt, truth, links


def test_a_tree_of_pairs_keeps_every_link_in_front_and_along_its_true_baseline():
    R, rays, oc, pt, truth, links = _chain(seed=5)
    lengths = np.bincount(np.bincount(pt))
    assert lengths[3:].sum() == 0  # only pairs: the homogeneous problem has 8 null vectors
    sol = solve_known_rotation(R, rays, oc, pt, int(pt.max()) + 1, anchor=0)
    assert np.all(sol.depth > 0) and sol.residual_px.max() < 1e-6
    for a, b in links:
        est = sol.position[b] - sol.position[a]
        true = truth.position[b] - truth.position[a]
        cos = est @ true / np.linalg.norm(est) / np.linalg.norm(true)
        assert cos > 1 - 1e-9, (a, b, cos)
