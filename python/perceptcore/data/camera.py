"""Where a simulated camera stands: the options of ``data generate``, and a default that frames
the robot.

:func:`frame_robot` looks at the robot's pixels, not at a bounding sphere (a sphere around an arm
that sweeps a wide range is mostly empty, and the robot ends up small). It renders poses spread
over the joint ranges (half at corners of the range box, where an arm reaches furthest) from three
sides and lifts the robot's pixels to surface points with the depth buffer, attached to their
links. Carried by forward kinematics into a thousand more poses, uniform over the ranges as the
uniform datasets are, those points bound where the robot can be. For each of 24 candidate directions (8 azimuths x 3 elevations) the camera is placed
so that this extent's projection is centred and spans ``SPAN`` of the frame in its larger
dimension; of those it keeps the direction in which the chosen joints move most visibly: the one
whose least visible joint moves its links' points fastest across the image. Last, renders of 128
uniform poses from there set the distance, so that their extent spans ``SPAN`` while the bound
stays within the frame.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..settings import SettingError

SPAN = 0.92  # share of the frame's larger dimension the robot's extent is placed to fill
HULL_SPAN = 0.98  # the most the bound on that extent may fill: the robot is never cut off
DEFAULT_FOV = 50.0
_POSES = 24  # poses rendered from three sides to find the robot's surface points
_EXTENT_POSES = 1024  # poses the points are carried into to bound the robot's extent
_SHAPE_POINTS = 400  # surface points kept per link
_CHECK_POSES = 128  # poses rendered to measure the extent
_SIZE = 64  # their render size
_AZIMUTHS = 8
_ELEVATIONS = (15.0, 35.0, 55.0)  # degrees above the horizon


def check_fov(fov: float) -> None:
    if not (math.isfinite(fov) and 1.0 <= fov <= 170.0):
        raise SettingError(f"`fov` must be in [1, 170] degrees, got {fov}")


@dataclass(frozen=True)
class View:
    """A pinhole camera looking from ``eye`` at ``target`` (world metres, z up) with a vertical
    and horizontal field of view of ``fov`` degrees (square images)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float = DEFAULT_FOV

    def __post_init__(self) -> None:
        for name in ("eye", "target"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"the camera's {name} must be three finite numbers x,y,z, got {value!r}")
        check_fov(self.fov)
        if np.allclose(self.eye, self.target):
            raise ValueError("the camera's eye and target are the same point")
        forward = np.subtract(self.target, self.eye)
        if np.linalg.norm(np.cross(forward, [0.0, 0.0, 1.0])) < 1e-6 * np.linalg.norm(forward):
            raise ValueError("the camera looks straight up or down; the image's up direction (world z) is undefined")

    def to_dict(self) -> dict:
        return {"eye": list(self.eye), "target": list(self.target), "fov": self.fov}

    @staticmethod
    def from_matrices(K: np.ndarray, E: np.ndarray) -> View:
        """The view of a square camera with intrinsics K (3x3, pixels) and world-to-camera
        extrinsics E (4x4, OpenCV axes), its target one metre ahead."""
        R, t = E[:3, :3], E[:3, 3]
        eye = -R.T @ t
        fov = math.degrees(2 * math.atan((K[0, 2] + 0.5) / K[0, 0]))
        return View(tuple(eye.tolist()), tuple((eye + R[2]).tolist()), fov)

    @staticmethod
    def from_dict(d: dict, where: str = "the camera") -> View:
        unknown = set(d) - {"eye", "target", "fov"}
        if unknown:
            raise ValueError(f"{where}: unknown key {', '.join(sorted(unknown))}; a camera has eye, target and fov")
        if "eye" not in d or "target" not in d:
            raise ValueError(f"{where}: needs both eye and target (x,y,z lists)")
        try:
            return View(
                tuple(float(v) for v in d["eye"]),
                tuple(float(v) for v in d["target"]),
                float(d.get("fov", DEFAULT_FOV)),
            )
        except TypeError:
            raise ValueError(f"{where}: eye and target must be lists of three numbers, fov a number") from None


def camera_view(
    eye: tuple | None, target: tuple | None, fov: float | None, file: str | os.PathLike | None
) -> View | None:
    """The view the ``--camera-eye``, ``--camera-target``, ``--fov`` and ``--camera FILE``
    options ask for: None where the camera is to frame the robot itself (at ``fov`` if given,
    which :func:`frame_robot` then takes)."""
    if file is not None:
        if eye is not None or target is not None:
            raise SettingError("`camera` FILE already gives eye and target; drop `camera_eye` and `camera_target`")
        try:
            d = json.loads(Path(file).read_text())
        except OSError as err:
            raise SettingError(f"`camera` {str(file)!r} cannot be read ({err.strerror})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise SettingError(f"`camera` {str(file)!r} is not JSON ({err})") from None
        if not isinstance(d, dict):
            raise SettingError(f"`camera` {str(file)!r} must hold a JSON object with eye, target and fov")
        if fov is not None:
            d = {**d, "fov": fov}
        return View.from_dict(d, f"camera file {str(file)!r}")
    if (eye is None) != (target is None):
        raise SettingError("give both `camera_eye` and `camera_target`, or neither (then the camera frames the robot)")
    if eye is None:
        return None
    return View(tuple(eye), tuple(target), DEFAULT_FOV if fov is None else fov)


def frame_robot(renderer, fov: float) -> View:
    """The view that frames ``renderer``'s robots (see the module docstring)."""
    states = _spread_states(renderer.low, renderer.high, np.random.default_rng(0), _POSES)
    centre, radius = _bounding_sphere(renderer, states)
    points, moving, shape = _robot_points(renderer, states, centre, radius, fov)
    if len(points) == 0:
        raise ValueError("the robot is not visible from any side; check the URDF's visual geometry")
    uniform = np.random.default_rng(1).uniform(renderer.low, renderer.high, (_EXTENT_POSES, len(renderer.low)))
    hull = _extreme_points(renderer, shape, uniform)
    best, best_score = None, -1.0
    for elevation in _ELEVATIONS:
        for azimuth in np.arange(_AZIMUTHS) * 2 * math.pi / _AZIMUTHS:
            e = math.radians(elevation)
            direction = np.array([math.cos(azimuth) * math.cos(e), math.sin(azimuth) * math.cos(e), math.sin(e)])
            eye, target = _fit(hull, direction, fov, centre, radius)
            score = _visible_motion(points, moving, eye, target, fov)
            if score > best_score:
                best, best_score = (eye, target), score
    eye, target = _zoom(renderer, *best, fov, hull, uniform[:_CHECK_POSES])
    return View(tuple(float(v) for v in eye), tuple(float(v) for v in target), fov)


def _zoom(renderer, eye, target, fov, hull, states) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target) moved along the line of sight so that the robot's rendered pixels over
    ``states`` span SPAN, but the extent ``hull`` (which the points over-estimate a little, and
    which the rendered poses under-estimate) no more than HULL_SPAN."""
    import pybullet

    p = renderer.p
    view = p.computeViewMatrix(eye.tolist(), target.tolist(), [0, 0, 1])
    projection = p.computeProjectionMatrixFOV(fov, 1.0, 0.05, 100.0)
    extent = RobotExtent()
    for state in states:
        renderer.set_state(state)
        seg = np.asarray(
            p.getCameraImage(_SIZE, _SIZE, view, projection, shadow=0, renderer=pybullet.ER_TINY_RENDERER)[4]
        ).reshape(1, _SIZE, _SIZE)
        extent.add(np.isin(seg, renderer.robots).astype(np.uint8))
    rendered = extent.summary()["span"]
    uv, _ = _project(hull, eye, target, fov)
    bound = float((uv.max(0) - uv.min(0)).max()) / 2
    zoom = min(SPAN / rendered, HULL_SPAN / bound) if rendered > 0 else 1.0
    return target + (eye - target) / zoom, target


def _sphere_directions(count: int) -> np.ndarray:
    """[count, 3] unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    fib = np.arange(count) + 0.5
    polar, turn = np.arccos(1 - 2 * fib / count), math.pi * (1 + 5**0.5) * fib
    return np.stack([np.cos(turn) * np.sin(polar), np.sin(turn) * np.sin(polar), np.cos(polar)], axis=1)


def _extreme_points(renderer, shape: dict, states: np.ndarray) -> np.ndarray:
    """[H, 3]: of the robot's surface points (``shape``: link -> points in the link's frame)
    carried by forward kinematics into every state, those furthest out along 1000 directions,
    which bound the robot's projection from any side."""
    directions = _sphere_directions(1000)
    # A rigid motion keeps a link's outermost points outermost, so the few points furthest out
    # along a denser set of directions in the link's own frame stand in for all of its points
    # (any point they miss lies within a hair of their hull) in the search over every state.
    dense = _sphere_directions(4000)
    shape = {link: points[np.unique((dense @ points.T).argmax(1))] for link, points in shape.items()}
    kept = np.zeros((0, 3))
    for batch in np.array_split(states, max(1, len(states) // 64)):
        world = [kept]
        for state in batch:
            for link, T in renderer.link_poses(state).items():
                if link in shape:
                    world.append(shape[link] @ T[:3, :3].T + T[:3, 3])
        world = np.concatenate(world)
        kept = world[np.unique((directions @ world.T).argmax(1))]
    return kept


def _spread_states(low: np.ndarray, high: np.ndarray, rng: np.random.Generator, count: int = _POSES) -> np.ndarray:
    """[count, n]: half uniform within the ranges, half at random corners of the range box."""
    n = len(low)
    uniform = rng.uniform(low, high, (count // 2, n))
    corners = np.where(rng.random((count - count // 2, n)) < 0.5, low, high)
    return np.concatenate([uniform, corners])


def _bounding_sphere(renderer, states: np.ndarray) -> tuple[np.ndarray, float]:
    points = []
    for state in states:
        renderer.set_state(state)
        for body in renderer.robots:
            for link in range(-1, renderer.p.getNumJoints(body)):
                points += list(renderer.p.getAABB(body, link))
    points = np.array(points)
    centre = (points.min(0) + points.max(0)) / 2
    return centre, float(np.linalg.norm(points - centre, axis=1).max())


def _axes(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) unit vectors of a camera at eye looking at target, world z up."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward), forward


def _robot_points(renderer, states, centre, radius, fov) -> tuple[np.ndarray, np.ndarray, dict]:
    """(points [P, 3], moving [P, n, 3], shape): world points on the robots seen from three sides
    in each state, each point's velocity per unit of each joint (zero where the joint does not
    move the point's link), and the points in their links' frames: (body, link) -> [m, 3]."""
    p = renderer.p
    import pybullet

    distance = radius / math.sin(math.radians(fov) / 2)
    sides = [np.array(v) / np.linalg.norm(v) for v in ([1.0, 0.25, 0.35], [-0.25, 1.0, 0.35], [0.3, -0.2, 1.0])]
    projection = p.computeProjectionMatrixFOV(fov, 1.0, 0.05, distance + 2 * radius)
    P = np.array(projection).reshape(4, 4).T
    ij = (np.indices((_SIZE, _SIZE)) + 0.5) / _SIZE
    ndc_x, ndc_y = 2 * ij[1] - 1, 1 - 2 * ij[0]
    joints = renderer.joint_ids
    downstream = [_downstream(p, body, joint) for body, joint in joints]
    points, moving, local = [], [], {}
    for state in states:
        poses = renderer.link_poses(state)
        axes = []
        for body, joint in joints:
            info = p.getJointInfo(body, joint)
            frame = p.getLinkState(body, joint, computeForwardKinematics=True)
            rotation = np.array(p.getMatrixFromQuaternion(frame[5])).reshape(3, 3)
            axes.append((body, joint, info[2] == p.JOINT_PRISMATIC, np.array(frame[4]), rotation @ np.array(info[13])))
        for side in sides:
            view = p.computeViewMatrix((centre + distance * side).tolist(), centre.tolist(), [0, 0, 1])
            _, _, _, depth, seg = p.getCameraImage(
                _SIZE,
                _SIZE,
                view,
                projection,
                shadow=0,
                renderer=pybullet.ER_TINY_RENDERER,
                flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            )
            seg = np.asarray(seg, np.int64).reshape(_SIZE, _SIZE)
            body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
            hit = np.isin(body, renderer.robots)
            if not hit.any():
                continue
            z = 2 * np.asarray(depth, np.float64).reshape(_SIZE, _SIZE)[hit] - 1
            clip = np.stack([ndc_x[hit], ndc_y[hit], z, np.ones_like(z)])
            world = np.linalg.inv(P @ np.array(view).reshape(4, 4).T) @ clip
            world = (world[:3] / world[3]).T
            link, owner = (seg[hit] >> 24) - 1, body[hit]
            velocity = np.zeros((len(world), len(joints), 3))
            for j, (b, _joint, prismatic, origin, axis) in enumerate(axes):
                moved = (owner == b) & downstream[j][link + 1]
                velocity[moved, j] = axis if prismatic else np.cross(axis, world[moved] - origin)
            points.append(world)
            moving.append(velocity)
            for key in set(zip(owner.tolist(), link.tolist())):
                on = (owner == key[0]) & (link == key[1])
                T = poses[key]
                local.setdefault(key, []).append((world[on] - T[:3, 3]) @ T[:3, :3])
    if not points:
        return np.zeros((0, 3)), np.zeros((0, len(joints), 3)), {}
    rng = np.random.default_rng(0)
    shape = {}
    for key, parts in local.items():
        cloud = np.concatenate(parts)
        shape[key] = cloud[rng.choice(len(cloud), min(len(cloud), _SHAPE_POINTS), replace=False)]
    return np.concatenate(points), np.concatenate(moving), shape


def _downstream(p, body: int, joint: int) -> np.ndarray:
    """bool [links + 1]: which links (index + 1; 0 the base) the joint moves."""
    count = p.getNumJoints(body)
    moved = np.zeros(count + 1, bool)
    for link in range(count):
        at = link
        while at >= 0 and at != joint:
            at = p.getJointInfo(body, at)[16]  # parent link
        moved[link + 1] = at == joint
    return moved


def _project(points: np.ndarray, eye: np.ndarray, target: np.ndarray, fov: float) -> tuple[np.ndarray, np.ndarray]:
    """(image coordinates [P, 2] in [-1, 1] across the frame, depth [P])."""
    right, up, forward = _axes(eye, target)
    rel = points - eye
    depth = np.maximum(rel @ forward, 1e-6)
    t = math.tan(math.radians(fov) / 2)
    return np.stack([rel @ right, rel @ up], axis=1) / (depth[:, None] * t), depth


def _fit(points, direction, fov, centre, radius, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target) looking along -direction with the points' projection centred, spanning SPAN."""
    target = centre.copy()
    distance = radius / math.sin(math.radians(fov) / 2)
    t = math.tan(math.radians(fov) / 2)
    for _ in range(iterations):
        eye = target + distance * direction
        uv, depth = _project(points, eye, target, fov)
        low, high = uv.min(0), uv.max(0)
        right, up, _ = _axes(eye, target)
        shift = (high + low) / 2 * t * distance
        target = target + shift[0] * right + shift[1] * up
        span = float((high - low).max()) / 2
        # Nearer than its nearest point plus a margin, the camera would stand inside the robot.
        nearest = float(depth.min())
        distance = max(distance * span / SPAN, distance - nearest + 0.1 * radius)
    return target + distance * direction, target


def _visible_motion(points, moving, eye, target, fov) -> float:
    """The least, over joints, of the mean image speed of the points each joint moves."""
    uv, depth = _project(points, eye, target, fov)
    right, up, forward = _axes(eye, target)
    t = math.tan(math.radians(fov) / 2)
    speeds = []
    for j in range(moving.shape[1]):
        v = moving[:, j]
        moved = np.abs(v).sum(1) > 0
        if not moved.any():
            speeds.append(0.0)
            continue
        # d(x / (z t))/ds = (dx - (x / z) dz) / (z t), for x along right and up.
        dz = v[moved] @ forward
        du = (v[moved] @ right - uv[moved, 0] * t * dz) / (depth[moved] * t)
        dv = (v[moved] @ up - uv[moved, 1] * t * dz) / (depth[moved] * t)
        speeds.append(float(np.hypot(du, dv).mean()))
    return min(speeds)


class RobotExtent:
    """How a sequence of masks (uint8 [b, S, S], 1 on the robot) frames the robot: the mean share
    of robot pixels, the span of the union of its pixels (its larger dimension, as a share of the
    frame's) and the share of frames in which it touches the border (cut off by the frame)."""

    def __init__(self) -> None:
        self.frames, self.pixels, self.touching = 0, 0.0, 0
        self.union: np.ndarray | None = None

    def add(self, masks: np.ndarray) -> None:
        robot = masks == 1
        self.union = robot.any(0) if self.union is None else self.union | robot.any(0)
        self.frames += len(robot)
        self.pixels += float(robot.mean(axis=(1, 2)).sum())
        edge = robot[:, 0].any(1) | robot[:, -1].any(1) | robot[:, :, 0].any(1) | robot[:, :, -1].any(1)
        self.touching += int(edge.sum())

    def summary(self) -> dict:
        if not self.frames:
            return {"mean_share": 0.0, "span": 0.0, "frames_touching_border": 0.0}
        rows, cols = np.flatnonzero(self.union.any(1)), np.flatnonzero(self.union.any(0))
        span = 0.0
        if len(rows):
            span = max((rows[-1] - rows[0] + 1) / self.union.shape[0], (cols[-1] - cols[0] + 1) / self.union.shape[1])
        return {
            "mean_share": self.pixels / self.frames,
            "span": float(span),
            "frames_touching_border": self.touching / self.frames,
        }
