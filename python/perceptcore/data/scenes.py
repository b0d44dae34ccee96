"""PyBullet robot scenes rendered by the CPU TinyRenderer (no GPU, no display).

``arm4``: a kuka_iiwa (pybullet_data) on a textured table over a checkered floor, its first four
joints driven, the paper's 4-dof WAM analogue. ``dual6``: two such arms side by side, the first
three joints of each, the 6-dof PR2 analogue. ``occluder=True`` adds a static box that hides part
of the arm in some poses. ``scene="urdf"`` loads a user's robot, drives the named joints and
places the camera where the user says or, by default, where it frames the robot's pixels over
the joint ranges (:mod:`perceptcore.data.camera`).

Joints are sampled within scene ranges (inside the joint limits) chosen so that the arm stays in
view and above the table; poses in which a robot touches the table, the occluder or the other
robot are rejected by the samplers.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..settings import SettingError
from .camera import DEFAULT_FOV, View, check_fov, frame_robot

KUKA = "kuka_iiwa/model.urdf"
SCENES = ("arm4", "dual6", "urdf")
NEAR, FAR = 0.05, 10.0
MASK_BACKGROUND, MASK_ROBOT, MASK_OCCLUDER, MASK_DISTRACTOR = 0, 1, 2, 3
DISTRACTOR_KINDS = ("box", "cylinder", "hand")


@dataclass(frozen=True)
class RobotSpec:
    urdf: str
    base: tuple[float, float, float]
    joints: tuple[str, ...]  # driven joints, by their URDF names
    low: tuple[float, ...] | None = None  # sampling range; None: the joint limits
    high: tuple[float, ...] | None = None
    prefix: str = ""  # prepended to joint names in the store (two arms of one model)
    base_yaw: float = 0.0
    ranges: tuple[tuple[str, float, float], ...] = ()  # (joint, low, high) in place of its URDF limits


@dataclass(frozen=True)
class SceneSpec:
    name: str
    robots: tuple[RobotSpec, ...]
    table: bool
    occluder: bool
    eye: tuple[float, float, float] | None  # None: placed from the robot's workspace
    target: tuple[float, float, float] | None
    fov: float = 46.0
    occluder_pose: tuple[float, float, float] = (0.75, 0.3, 1.12)
    occluder_half: tuple[float, float, float] = (0.04, 0.09, 0.24)
    distractors: int = 0  # objects that move in front of the robot (Renderer.render's distractors)
    distractor_seed: int = 0  # their shapes and colours


TABLE_TOP = 0.626  # height of pybullet_data's table/table.urdf
_KUKA_JOINTS = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))


def make_scene(
    name: str,
    *,
    occluder: bool = False,
    urdf: str | None = None,
    joints: list[str] | None = None,
    view: View | None = None,
    fov: float | None = None,
    joint_ranges: dict[str, tuple[float, float]] | None = None,
) -> SceneSpec:
    """The scene called ``name`` (arm4, dual6, or urdf with ``urdf`` and ``joints``). For urdf,
    ``view`` places the camera (else it frames the robot, at ``fov`` degrees) and
    ``joint_ranges`` (name -> (low, high)) replaces joints' URDF limits."""
    if name != "urdf" and (view is not None or fov is not None or joint_ranges):
        raise SettingError(f"the camera and joint-range options are for `urdf` robots; scene {name!r} has its own")
    if name == "arm4":
        arm = RobotSpec(KUKA, (0.0, 0.0, TABLE_TOP), _KUKA_JOINTS[:4], (-1.5, -1.0, -1.5, -1.8), (1.5, 1.0, 1.5, 1.8))
        return SceneSpec("arm4", (arm,), True, occluder, (1.8, 0.4, 1.5), (0.0, 0.0, 1.28))
    if name == "dual6":
        low, high = (-1.2, -0.9, -1.5), (1.2, 0.9, 1.5)
        left = RobotSpec(KUKA, (0.0, 0.45, TABLE_TOP), _KUKA_JOINTS[:3], low, high, "left_")
        right = RobotSpec(KUKA, (0.0, -0.45, TABLE_TOP), _KUKA_JOINTS[:3], low, high, "right_")
        return SceneSpec(
            "dual6",
            (left, right),
            True,
            occluder,
            (2.3, 0.0, 1.6),
            (0.0, 0.0, 1.22),
            fov=50.0,
            occluder_pose=(0.9, 0.3, 1.1),
        )
    if name == "urdf":
        if not urdf or not joints:
            raise SettingError("scene 'urdf' needs `urdf` FILE and `joints` a,b,c")
        if not Path(urdf).is_file():
            raise FileNotFoundError(f"URDF {urdf!r} does not exist")
        ranges = tuple((joint, float(lo), float(hi)) for joint, (lo, hi) in (joint_ranges or {}).items())
        for joint, lo, hi in ranges:
            if joint not in joints:
                raise SettingError(f"`joint_ranges` {joint}: not one of the driven `joints` ({', '.join(joints)})")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SettingError(f"`joint_ranges` {joint}={lo:g}:{hi:g}: needs finite LO < HI")
        robot = RobotSpec(str(Path(urdf).resolve()), (0.0, 0.0, 0.0), tuple(joints), ranges=ranges)
        if view is None:
            fov = DEFAULT_FOV if fov is None else fov
            check_fov(fov)
            return SceneSpec("urdf", (robot,), False, occluder, None, None, fov=fov)
        return SceneSpec("urdf", (robot,), False, occluder, view.eye, view.target, fov=view.fov)
    raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")


@contextlib.contextmanager
def _quiet_native_output() -> Iterator[None]:
    """PyBullet's C code prints banners on file descriptors 1 and 2 when it loads and connects;
    keep them out of our output (Python exceptions are still raised and shown)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # what C's stdio buffered goes to /dev/null too
        for fd, copy in enumerate(saved, start=1):
            os.dup2(copy, fd)
            os.close(copy)


class Renderer:
    """One PyBullet DIRECT client holding a scene; renders RGB, masks and depth for joint states."""

    def __init__(self, spec: SceneSpec, size: int, supersample: int = 1) -> None:
        if not 1 <= supersample <= 8:
            raise ValueError(f"supersample must be in [1, 8], got {supersample}")
        with _quiet_native_output():
            import pybullet
            import pybullet_data
            from pybullet_utils.bullet_client import BulletClient

            self.p = p = BulletClient(connection_mode=pybullet.DIRECT)
        self.spec, self.size, self.supersample = spec, size, supersample
        p.setAdditionalSearchPath(pybullet_data.getDataPath())
        p.loadURDF("plane.urdf")
        self.obstacles = []
        if spec.table:
            self.obstacles.append(p.loadURDF("table/table.urdf", [0, 0, 0], useFixedBase=True))
        self.robots, self.joint_ids, names, low, high = [], [], [], [], []
        self.unlimited: list[str] = []  # joints without URDF limits, sampled over [-pi, pi]
        for robot in spec.robots:
            try:
                body = p.loadURDF(
                    robot.urdf, robot.base, p.getQuaternionFromEuler([0, 0, robot.base_yaw]), useFixedBase=True
                )
            except pybullet.error as err:
                raise ValueError(f"PyBullet cannot load the URDF {robot.urdf!r} ({err})") from None
            by_name = {p.getJointInfo(body, j)[1].decode(): j for j in range(p.getNumJoints(body))}
            given = {name: (a, b) for name, a, b in robot.ranges}
            for joint in robot.joints:
                if joint not in by_name:
                    raise ValueError(f"joint {joint!r} is not in {robot.urdf!r}; it has {', '.join(by_name)}")
                info = p.getJointInfo(body, by_name[joint])
                if info[2] not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                    raise ValueError(f"joint {joint!r} of {robot.urdf!r} is fixed, not revolute or prismatic")
                self.joint_ids.append((body, by_name[joint]))
                names.append(robot.prefix + joint)
                lo, hi = info[8], info[9]
                if joint in given:
                    lo, hi = given[joint]
                elif not lo < hi:  # a continuous joint has no limits
                    lo, hi = -math.pi, math.pi
                    self.unlimited.append(robot.prefix + joint)
                low.append(lo)
                high.append(hi)
            if robot.low is not None:
                low[-len(robot.joints) :] = np.maximum(robot.low, low[-len(robot.joints) :])
                high[-len(robot.joints) :] = np.minimum(robot.high, high[-len(robot.joints) :])
            self.robots.append(body)
        self.joint_names = names
        self.low, self.high = np.array(low, np.float64), np.array(high, np.float64)
        if spec.name == "urdf":
            self._stand_on_floor()
        self.view_spec = View(spec.eye, spec.target, spec.fov) if spec.eye is not None else frame_robot(self, spec.fov)
        self.eye, self.target = np.array(self.view_spec.eye), np.array(self.view_spec.target)
        self.occluder = None
        if spec.occluder:
            shape = p.createVisualShape(p.GEOM_BOX, halfExtents=spec.occluder_half, rgbaColor=[0.35, 0.55, 0.3, 1])
            collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=spec.occluder_half)
            pose = spec.occluder_pose if spec.name != "urdf" else tuple(0.55 * self.eye + 0.45 * self.target)
            self.occluder = p.createMultiBody(0, collision, shape, pose)
            self.obstacles.append(self.occluder)
        rng = np.random.default_rng(spec.distractor_seed)
        self.distractors = [self._distractor(DISTRACTOR_KINDS[i % 3], rng) for i in range(spec.distractors)]
        self.view = p.computeViewMatrix(self.eye.tolist(), self.target.tolist(), [0, 0, 1])
        self.projection = p.computeProjectionMatrixFOV(spec.fov, 1.0, NEAR, FAR)

    def _stand_on_floor(self) -> None:
        """Lifts a user's robot whose lowest point in its mid-range pose is under the floor (a
        quadruped whose base frame is in its trunk) so that it stands on the floor there; an
        arm whose base is on the floor stays where it is."""
        self.set_state((self.low + self.high) / 2)
        for body in self.robots:
            lowest = min(self.p.getAABB(body, link)[0][2] for link in range(-1, self.p.getNumJoints(body)))
            if lowest < 0:
                position, orientation = self.p.getBasePositionAndOrientation(body)
                self.p.resetBasePositionAndOrientation(
                    body, [position[0], position[1], position[2] - lowest], orientation
                )

    @property
    def dof(self) -> int:
        return len(self.joint_ids)

    def set_state(self, state: np.ndarray) -> None:
        for (body, joint), value in zip(self.joint_ids, state):
            self.p.resetJointState(body, joint, float(value))

    def in_collision(self, state: np.ndarray) -> bool:
        """Whether a robot touches the table, the occluder or another robot in this state (the
        links standing on the table, the base and the first link, are not counted)."""
        self.set_state(state)
        self.p.performCollisionDetection()
        for i, body in enumerate(self.robots):
            for other in self.obstacles + self.robots[i + 1 :]:
                for contact in self.p.getClosestPoints(body, other, 0.0):
                    if contact[3] >= 1 and contact[8] < 0:
                        return True
        return False

    def _distractor(self, kind: str, rng: np.random.Generator) -> tuple[int, list[float]]:
        """A visual-only body (it collides with nothing) of a random size and colour: a box, a
        cylinder, or a hand (a palm and four fingers); (its id, its orientation)."""
        p = self.p
        colour = [*rng.uniform(0.05, 0.95, 3).tolist(), 1.0]
        if kind == "box":
            shape = p.createVisualShape(p.GEOM_BOX, halfExtents=rng.uniform(0.03, 0.09, 3).tolist(), rgbaColor=colour)
        elif kind == "cylinder":
            radius, length = float(rng.uniform(0.025, 0.06)), float(rng.uniform(0.1, 0.3))
            shape = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=colour)
        else:
            finger = float(rng.uniform(0.012, 0.018))
            shape = p.createVisualShapeArray(
                shapeTypes=[p.GEOM_BOX] + [p.GEOM_CAPSULE] * 4,
                halfExtents=[[0.045, 0.015, 0.05]] + [[0, 0, 0]] * 4,
                radii=[0.0] + [finger] * 4,
                lengths=[0.0] + [0.06] * 4,
                visualFramePositions=[[0, 0, 0]] + [[x, 0, 0.09] for x in (-0.033, -0.011, 0.011, 0.033)],
                rgbaColors=[colour] * 5,
            )
        orientation = p.getQuaternionFromEuler(rng.uniform(-math.pi, math.pi, 3).tolist())
        body = p.createMultiBody(0, -1, shape, [0, 0, -10], orientation)
        return body, list(orientation)

    def render(
        self, state: np.ndarray, distractors: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb uint8 [S, S, 3], mask uint8 [S, S] (0 background, 1 robot, 2 occluder, 3
        distractor) and depth float32 [S, S] in metres for one joint state, the distractors at
        ``distractors`` [D, 3] (world positions; None: out of view). With ``supersample`` f > 1 the colours are
        the mean of f x f samples per pixel, as a camera integrates over its pixel's area (the
        renderer alone samples one point, so an edge pixel is wholly one surface or the other);
        mask and depth stay those of the pixel's centre."""
        self.set_state(state)
        for k, (body, orientation) in enumerate(self.distractors):
            position = [0.0, 0.0, -10.0] if distractors is None else distractors[k].tolist()
            self.p.resetBasePositionAndOrientation(body, position, orientation)
        S = self.size
        rgba, zbuffer, seg = self._camera(S)
        f = self.supersample
        if f > 1:
            fine = self._camera(S * f)[0][:, :, :3].reshape(S, f, S, f, 3).astype(np.float32)
            rgb = np.rint(fine.mean(axis=(1, 3))).astype(np.uint8)
        else:
            rgb = rgba[:, :, :3].copy()
        mask = np.zeros((S, S), np.uint8)
        mask[np.isin(seg, self.robots)] = MASK_ROBOT
        if self.occluder is not None:
            mask[seg == self.occluder] = MASK_OCCLUDER
        if self.distractors:
            mask[np.isin(seg, [body for body, _ in self.distractors])] = MASK_DISTRACTOR
        depth = (NEAR * FAR / (FAR - (FAR - NEAR) * zbuffer)).astype(np.float32)
        return rgb, mask, depth

    def _camera(self, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgba uint8 [size, size, 4], z-buffer [size, size], segmentation [size, size]) of the
        current state, the whole view at size x size."""
        import pybullet

        _, _, rgba, zbuffer, seg = self.p.getCameraImage(
            size,
            size,
            self.view,
            self.projection,
            shadow=0,
            lightDirection=[1, 1, 2],
            renderer=pybullet.ER_TINY_RENDERER,
        )
        return (
            np.asarray(rgba, np.uint8).reshape(size, size, 4),
            np.asarray(zbuffer, np.float64).reshape(size, size),
            np.asarray(seg).reshape(size, size),
        )

    def surface(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What each pixel sees in this state: body id int [S, S] (-1 for nothing), link index
        int [S, S] (-1 for a base) and depth float64 [S, S] in metres."""
        import pybullet

        self.set_state(state)
        S = self.size
        _, _, _, zbuffer, seg = self.p.getCameraImage(
            S,
            S,
            self.view,
            self.projection,
            shadow=0,
            renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        )
        seg = np.asarray(seg, np.int64).reshape(S, S)
        body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        link = np.where(seg >= 0, (seg >> 24) - 1, -1)
        z = np.asarray(zbuffer, np.float64).reshape(S, S)
        return body, link, NEAR * FAR / (FAR - (FAR - NEAR) * z)

    def link_poses(self, state: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
        """4x4 world pose of every robot link (link -1: the base) in this state."""
        self.set_state(state)
        poses = {}
        for body in self.robots:
            for link in range(-1, self.p.getNumJoints(body)):
                if link < 0:
                    position, orientation = self.p.getBasePositionAndOrientation(body)
                else:
                    position, orientation = self.p.getLinkState(body, link, computeForwardKinematics=True)[4:6]
                T = np.eye(4)
                T[:3, :3] = np.array(self.p.getMatrixFromQuaternion(orientation)).reshape(3, 3)
                T[:3, 3] = position
                poses[(body, link)] = T
        return poses

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole K in pixels, pixel centres at integer coordinates (OpenCV convention)."""
        f = (self.size / 2) / math.tan(math.radians(self.spec.fov) / 2)
        c = (self.size - 1) / 2
        return np.array([[f, 0, c], [0, f, c], [0, 0, 1]])

    def extrinsics(self) -> np.ndarray:
        """4x4 world-to-camera transform with OpenCV axes (x right, y down, z forward)."""
        gl = np.array(self.view, np.float64).reshape(4, 4).T  # PyBullet's matrices are column-major
        return np.diag([1.0, -1.0, -1.0, 1.0]) @ gl

    def close(self) -> None:
        self.p.disconnect()


def renderer_for(attrs: dict, size: int | None = None) -> Renderer | None:
    """The simulator that rendered a store with these attributes (``PerceptDataset.attrs``), at
    its size or at ``size``; None for recorded data."""
    source = attrs.get("source", {})
    if source.get("generator") != "perceptcore data generate":
        return None
    user = {}
    if source["scene"] == "urdf" and "camera" in source:
        camera = {key: source["camera"][key] for key in ("eye", "target", "fov")}
        user = {"view": View.from_dict(camera), "joint_ranges": source["joint_ranges"]}
    elif source["scene"] == "urdf":  # written before the camera was recorded: its matrices say where it was
        user = {
            "view": View.from_matrices(np.asarray(attrs["camera_intrinsics"]), np.asarray(attrs["camera_extrinsics"]))
        }
    spec = make_scene(
        source["scene"],
        occluder=bool(source.get("occluder")),
        urdf=source.get("urdf"),
        joints=source.get("joints"),
        **user,
    )
    return Renderer(spec, int(size if size is not None else source["size"]), int(source.get("supersample", 1)))
