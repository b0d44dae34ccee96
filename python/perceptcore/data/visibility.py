"""Ground-truth occlusion from the simulator: which robot pixels of the image at state x1 are
hidden in the image at state x2.

Each robot pixel of o1 is carried to its 3-D surface point (its depth, back-projected with the
camera's intrinsics and extrinsics), expressed in the frame of the link it belongs to, moved with
that link to x2 by forward kinematics, and projected again. It is occluded in o2 where what is
rendered at x2 at that pixel is another object or link (the occluder, another link, the other
arm) nearer than the point by more than ``tolerance``, or where it leaves the image. A point
that turns away from the camera on its own link (a link rolling about its axis) is not counted:
nothing came in front of it, and no flow field can tell it apart from its neighbours.
"""

from __future__ import annotations

import numpy as np

from .scenes import Renderer


def occlusion_truth(
    renderer: Renderer, x1: np.ndarray, x2: np.ndarray, tolerance: float = 0.03
) -> tuple[np.ndarray, np.ndarray]:
    """(robot bool [S, S]: the robot's pixels in o1, occluded bool [S, S]: those hidden in o2)."""
    robot, occluded, _ = carry(renderer, x1, x2, tolerance)
    return robot, occluded


def true_flow(renderer: Renderer, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Flow float32 [2, S, S] in pixels on o1's grid, (x, y): where each robot pixel of o1 is
    in o2, seen or hidden; 0 on the rest of the scene, which does not move."""
    return carry(renderer, x1, x2)[2]


def carry(
    renderer: Renderer, x1: np.ndarray, x2: np.ndarray, tolerance: float = 0.03
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(robot, occluded, flow): :func:`occlusion_truth` and :func:`true_flow` from one carrying
    of o1's robot pixels to x2."""
    body1, link1, depth1 = renderer.surface(x1)
    poses1 = renderer.link_poses(x1)
    robot = np.isin(body1, renderer.robots)
    v, u = np.nonzero(robot)
    K, E = renderer.intrinsics(), renderer.extrinsics()
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    camera = rays * depth1[v, u]
    world = np.linalg.inv(E) @ np.vstack([camera, np.ones(len(u))])
    body2, link2, depth2 = renderer.surface(x2)
    poses2 = renderer.link_poses(x2)
    moved = np.empty_like(world)
    keys = list(zip(body1[v, u].tolist(), link1[v, u].tolist()))
    for key in set(keys):
        cols = np.array([k == key for k in keys])
        moved[:, cols] = poses2[key] @ np.linalg.inv(poses1[key]) @ world[:, cols]
    camera2 = (E @ moved)[:3]
    z2 = camera2[2]
    pixels = K @ camera2
    ahead = z2 > 0
    S = renderer.size
    flow = np.zeros((2, S, S), np.float32)
    flow[0, v[ahead], u[ahead]] = pixels[0, ahead] / z2[ahead] - u[ahead]
    flow[1, v[ahead], u[ahead]] = pixels[1, ahead] / z2[ahead] - v[ahead]
    u2 = np.round(u + flow[0, v, u]).astype(np.int64)
    v2 = np.round(v + flow[1, v, u]).astype(np.int64)
    inside = ahead & (u2 >= 0) & (u2 < S) & (v2 >= 0) & (v2 < S)
    hidden = ~inside
    vi, ui = v2[inside], u2[inside]
    other = (body2[vi, ui] != body1[v, u][inside]) | (link2[vi, ui] != link1[v, u][inside])
    hidden[inside] = other & (depth2[vi, ui] < z2[inside] - tolerance)
    occluded = np.zeros((S, S), bool)
    occluded[v, u] = hidden
    return robot, occluded, flow
