"""Simulated datasets: joint states sampled in one of three modes, rendered in parallel, stored.

Modes: ``uniform`` (independent frames, joints uniform within the scene's ranges; each frame is
its own trajectory), ``linear`` (straight joint-space lines from a random start towards a random
goal, slowed so that no joint exceeds ``max_speed``), ``smooth`` (a sum of three sinusoids per
joint, so velocity and acceleration vary, within the ranges and the same speed bound). Poses in
collision are resampled. States come from one seeded generator in the main process and rendering
is deterministic, so the same arguments give the same bytes with any number of workers.

Example:
    >>> import os, tempfile
    >>> from perceptcore import data
    >>> from perceptcore.data import sim
    >>> path = sim.generate(os.path.join(tempfile.mkdtemp(), "arm4.h5"), n=8, image_size=16, progress=False)
    >>> store = data.open(path)
    >>> len(store), store.image_size, len(store.joint_names)
    (8, (16, 16), 4)
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import os
import signal
import sys
import threading
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import numpy as np

from .._io import progress_bar
from ..settings import (
    STORE_SIDES,
    SettingError,
    check_at_least,
    check_within,
    joint_range,
    names,
    point,
    seed_setting,
    setting,
)
from .camera import DEFAULT_FOV, RobotExtent, View, camera_view
from .scenes import Renderer, SceneSpec, make_scene
from .shards import Shard, shard_setting
from .splits import DEFAULT_SPLITS, assign_splits, parse_splits
from .store import Camera, StoreWriter

MODES = ("uniform", "linear", "smooth")
MAX_CAMERAS = 8
SCENES = ("arm4", "dual6", "urdf")
CHUNK = 16  # frames per rendering task
MAX_TRIES = 1000
MAX_DISTRACTORS = 8
SMALL_ROBOT = 0.03  # mean share of robot pixels below which data generate warns


def free_state(renderer: Renderer, rng: np.random.Generator) -> np.ndarray:
    """A random joint state within the ranges in which no robot touches anything."""
    for _ in range(MAX_TRIES):
        state = rng.uniform(renderer.low, renderer.high)
        if not renderer.in_collision(state):
            return state
    raise ValueError(f"found no collision-free state in {MAX_TRIES} tries; check the joint ranges")


def _free_path(renderer: Renderer, make_path) -> np.ndarray:
    for _ in range(MAX_TRIES):
        path = make_path()
        if not any(renderer.in_collision(state) for state in path):
            return path
    raise SettingError(f"found no collision-free trajectory in {MAX_TRIES} tries; lower `frames` or check the ranges")


def linear_path(renderer: Renderer, rng: np.random.Generator, frames: int, fps: float, max_speed: float) -> np.ndarray:
    """[frames, n]: from a free start towards a random goal, scaled so no joint is faster than
    ``max_speed`` (rad/s)."""
    start = free_state(renderer, rng)
    goal = rng.uniform(renderer.low, renderer.high)
    duration = (frames - 1) / fps
    step = goal - start
    peak = np.abs(step).max() / max(duration, 1e-12)
    if peak > max_speed:
        step *= max_speed / peak
    return start + np.linspace(0.0, 1.0, frames)[:, None] * step


def smooth_path(renderer: Renderer, rng: np.random.Generator, frames: int, fps: float, max_speed: float) -> np.ndarray:
    """[frames, n]: per joint, centre + sum of three sinusoids with 1 to 3 periods over the
    trajectory and random phases; amplitudes scaled to keep within the ranges and under
    ``max_speed`` (rad/s) everywhere."""
    n = renderer.dof
    t = np.arange(frames) / fps
    duration = max((frames - 1) / fps, 1e-12)
    freq = rng.uniform(1.0, 3.0, (3, n)) / duration
    phase = rng.uniform(0, 2 * math.pi, (3, n))
    amp = rng.uniform(-1.0, 1.0, (3, n))
    half = (renderer.high - renderer.low) / 2
    # Bounds: |x - centre| <= sum |a| and |dx/dt| <= sum 2 pi f |a|.
    scale = np.minimum(0.8 * half / np.abs(amp).sum(0), max_speed / (2 * math.pi * freq * np.abs(amp)).sum(0))
    amp *= scale
    reach = np.abs(amp).sum(0)
    centre = rng.uniform(renderer.low + reach, renderer.high - reach)
    wave = (amp[:, None, :] * np.sin(2 * math.pi * freq[:, None, :] * t[None, :, None] + phase[:, None, :])).sum(0)
    return centre + wave


def sample_states(
    renderer: Renderer,
    mode: str,
    rng: np.random.Generator,
    *,
    n: int,
    trajectories: int,
    frames: int,
    fps: float,
    max_speed: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states [N, n], trajectory [N], time [N]) for the mode."""
    if mode == "uniform":
        states = np.stack([free_state(renderer, rng) for _ in range(n)])
        return states, np.arange(n, dtype=np.int64), np.zeros(n)
    make = {"linear": linear_path, "smooth": smooth_path}.get(mode)
    if make is None:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    paths = [_free_path(renderer, lambda: make(renderer, rng, frames, fps, max_speed)) for _ in range(trajectories)]
    trajectory = np.repeat(np.arange(trajectories, dtype=np.int64), frames)
    time = np.tile(np.arange(frames) / fps, trajectories)
    return np.concatenate(paths), trajectory, time


def distractor_paths(
    renderer: Renderer, count: int, trajectory: np.ndarray, time: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """World positions [N, count, 3] of the distractors at each frame: each sweeps the view on a
    plane facing the camera, 35 to 65% of the way from the camera to what it looks at, along a
    sum of two sinusoids (0.05 to 0.25 Hz) across up to 80% of the view's half-width; a path per
    trajectory, and a random position per frame where the frames are independent (uniform)."""
    eye, target = renderer.eye, renderer.target
    distance = float(np.linalg.norm(target - eye))
    forward = (target - eye) / distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.cross(right, forward)
    half = math.tan(math.radians(renderer.view_spec.fov) / 2)
    out = np.empty((len(trajectory), count, 3))
    order = np.argsort(trajectory, kind="stable")  # each trajectory's rows, in order, without a scan each
    starts = np.unique(trajectory[order], return_index=True)[1]
    for rows in np.split(order, starts[1:]):
        t = np.asarray(time, np.float64)[rows]
        for k in range(count):
            depth = rng.uniform(0.35, 0.65) * distance
            reach = 0.8 * depth * half
            if np.ptp(t) > 0:
                frequency, phase = rng.uniform(0.05, 0.25, 2), rng.uniform(0, 2 * math.pi, 2)
                offsets = reach * np.sin(2 * math.pi * frequency * t[:, None] + phase)
            else:
                offsets = rng.uniform(-reach, reach, (len(rows), 2))
            out[rows, k] = eye + depth * forward + offsets[:, :1] * right + offsets[:, 1:] * up
    return out


def _render_all(renderer: Renderer, chunk: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb [b, S, S, 3], masks [b, S, S], depth [b, S, S]) for a chunk (states [b, n],
    distractor positions [b, D, 3] or None)."""
    states, distractors = chunk
    rgb, masks, depth = zip(
        *(renderer.render(state, None if distractors is None else distractors[i]) for i, state in enumerate(states))
    )
    return np.stack(rgb), np.stack(masks), np.stack(depth)


def _render_worker(connection, spec: SceneSpec, size: int, supersample: int) -> None:
    """A rendering process: chunks of states in, (rgb, masks, depth) out, until None."""
    renderer = Renderer(spec, size, supersample)
    try:
        while (chunk := connection.recv()) is not None:
            connection.send(_render_all(renderer, chunk))
    except EOFError:  # the parent has gone
        pass
    finally:
        renderer.close()


class RenderPool:
    """Worker processes, each on its own pipe, rendering chunks in order. Chunk i goes to
    worker i mod N, with two chunks in flight per worker. Unlike ``multiprocessing.Pool`` it has
    no handler threads and no locks shared between processes, so stopping it (Ctrl-C, SIGTERM)
    kills the workers and cannot hang: a Pool whose worker was terminated while sending a result
    kept that queue's lock held, and its ``terminate()`` waited for it forever."""

    IN_FLIGHT = 2

    def __init__(self, workers: int, spec: SceneSpec, size: int, supersample: int) -> None:
        # Forked before any file or progress-bar thread exists; each worker opens its own PyBullet
        # client. Fork starts in milliseconds where spawn re-imports torch.
        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
        self.processes, self.connections = [], []
        with _worker_signals():
            for _ in range(workers):
                parent, child = context.Pipe()
                process = context.Process(target=_render_worker, args=(child, spec, size, supersample), daemon=True)
                process.start()
                child.close()
                self.processes.append(process)
                self.connections.append(parent)

    def imap(self, chunks: list[np.ndarray]):
        """The render of each chunk, in order."""
        n = len(self.connections)
        sent = 0
        for i in range(len(chunks)):
            try:
                while sent < len(chunks) and sent < i + n * self.IN_FLIGHT:
                    self.connections[sent % n].send(chunks[sent])
                    sent += 1
                result = self.connections[i % n].recv()
            except (EOFError, OSError):
                self.processes[i % n].join(timeout=1)
                code = self.processes[i % n].exitcode
                raise RuntimeError(f"a rendering process ended unexpectedly (exit status {code})") from None
            yield result

    def close(self) -> None:
        """Stops the workers at once (they hold nothing the parent needs) and waits for them."""
        for process in self.processes:
            process.kill()
        for process in self.processes:
            process.join()
        for connection in self.connections:
            connection.close()


@contextlib.contextmanager
def _worker_signals():
    """The signal dispositions workers are forked with. Ctrl-C reaches the whole process group:
    the parent kills the workers (:meth:`RenderPool.close`), and a worker that raised
    KeyboardInterrupt itself would print a traceback; so workers ignore SIGINT from their first
    instruction on, and die of SIGTERM (the parent's SIGTERM handler cleans up the parent's
    files, not theirs)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    interrupt = signal.signal(signal.SIGINT, signal.SIG_IGN)
    terminate = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, interrupt)
        signal.signal(signal.SIGTERM, terminate)


def _warn_if_small(extent: dict) -> None:
    if extent["mean_share"] < SMALL_ROBOT:
        print(
            f"warning: the robot covers {100 * extent['mean_share']:.1f}% of the pixels on average (its extent "
            f"spans {100 * extent['span']:.0f}% of the frame); models learn a small robot poorly: narrow the "
            f"sampled motion with --joint-range NAME=LO:HI or frame it closer with --camera-eye, --camera-target "
            f"and --fov",
            file=sys.stderr,
        )


@dataclass
class GenerateSettings:
    """What ``perceptcore data generate`` renders (see the module docstring for the modes)."""

    scene: str = setting("arm4", "the simulated scene (urdf: your robot, with --urdf)", choices=SCENES)
    occluder: bool = setting(False, "add a static box that hides part of the arm")
    urdf: str | None = setting(None, "your robot's URDF (implies --scene urdf)")
    joints: list[str] | None = setting(None, "driven joints of --urdf, comma separated", parse=names)
    joint_ranges: dict[str, tuple[float, float]] = setting(
        {},
        "sample joint NAME of --urdf in [LO, HI] (radians or metres) instead of its URDF limits; repeatable",
        flag="--joint-range",
        parse=joint_range,
        repeat=True,
        metavar="NAME=LO:HI",
    )
    camera_eye: tuple[float, float, float] | None = setting(
        None, "camera position for --urdf, in metres", parse=point, metavar="X,Y,Z"
    )
    camera_target: tuple[float, float, float] | None = setting(
        None, "the point the camera looks at", parse=point, metavar="X,Y,Z"
    )
    fov: float | None = setting(None, f"field of view for --urdf (default {DEFAULT_FOV:g})", metavar="DEG")
    camera: str | None = setting(
        None,
        'a JSON file {"eye": [x, y, z], "target": [x, y, z], "fov": deg}; without any camera option the '
        "camera frames the robot over its joint ranges",
        metavar="FILE",
    )
    mode: str = setting("uniform", "how joint states are sampled", choices=MODES)
    n: int = setting(1000, "frames, for uniform")
    trajectories: int = setting(10, "trajectories, for linear and smooth")
    frames: int = setting(450, "frames per trajectory")
    fps: float = setting(30.0, "frame rate of linear and smooth trajectories")
    max_speed: float = setting(10.0, "joint speed bound in deg/s")
    image_size: int = setting(64, "image side in pixels (the paper's: 256)", flag="--size", metavar="SIDE")
    seed: int = seed_setting("the states and the splits")
    workers: int = setting(1, "rendering processes")
    depth: bool = setting(False, "also store depth in metres")
    supersample: int = setting(
        1, "average F x F colour samples per pixel, as a camera does (1: one sample)", metavar="F"
    )
    distractors: int = setting(
        0,
        "objects of random size and colour (boxes, cylinders, hands) moving in front of the robot along "
        "smooth paths; their pixels are 3 in the masks",
        metavar="N",
    )
    splits: str = setting(DEFAULT_SPLITS, "split sizes, name=size,...")
    cameras: int = setting(
        1,
        "cameras that see each state: cam0 placed as the camera options say, the others turned about "
        "the vertical through its target, 360/N degrees apart",
        metavar="N",
    )
    camera_step: float | None = setting(
        None,
        "degrees between neighbouring cameras of --cameras (default 360/N): 90 puts two side by side",
        metavar="DEG",
    )
    shard: Shard | None = shard_setting("render", "trajectories")

    def __post_init__(self) -> None:
        if self.urdf and self.scene != "urdf":
            self.scene = "urdf"
        if self.scene not in SCENES:
            raise SettingError(f"unknown `scene` {self.scene!r}; choose one of {', '.join(SCENES)}")
        if self.mode not in MODES:
            raise SettingError(f"unknown `mode` {self.mode!r}; choose one of {', '.join(MODES)}")
        check_at_least(self, 1, "n", "trajectories", "frames", "workers")
        check_within(self, "image_size", *STORE_SIDES)
        check_within(self, "supersample", 1, 8)
        check_within(self, "distractors", 0, MAX_DISTRACTORS)
        check_within(self, "cameras", 1, MAX_CAMERAS)
        if self.camera_step is not None:
            check_within(self, "camera_step", -360.0, 360.0)
        if not (self.max_speed > 0 and self.fps > 0):
            raise SettingError(f"`max_speed` and `fps` must be > 0, got {self.max_speed} and {self.fps}")
        parse_splits(self.splits)
        if self.shard is not None:
            self.shard = Shard.parse(self.shard)


def generate(
    out: str | os.PathLike,
    settings: GenerateSettings | None = None,
    *,
    view: View | None = None,
    progress: bool = True,
    **fields,
) -> Path:
    """Renders a simulated dataset into the store at ``out`` and returns its path.

    ``settings``, or the defaults with ``fields`` replaced (``generate(out, n=100)``): ``n``
    frames for ``uniform``; ``trajectories`` x ``frames`` at ``fps`` for ``linear`` and
    ``smooth``. Masks are always stored, depth with ``depth=True``. ``supersample`` f > 1
    averages f x f colour samples per pixel (see :meth:`Renderer.render`). For a URDF robot,
    ``view`` (or the camera settings) places the camera (default: it frames the robot, at
    ``fov`` degrees) and ``joint_ranges`` replaces joints' URDF limits. A robot covering less
    than ``SMALL_ROBOT`` of the pixels on average draws a warning on stderr. See the module
    docstring.
    """
    s = dataclasses.replace(settings or GenerateSettings(), **fields)
    view = view or camera_view(s.camera_eye, s.camera_target, s.fov, s.camera)
    split_sizes = parse_splits(s.splits)
    spec = make_scene(
        s.scene, occluder=s.occluder, urdf=s.urdf, joints=s.joints, view=view, fov=s.fov, joint_ranges=s.joint_ranges
    )
    spec = dataclasses.replace(spec, distractors=s.distractors, distractor_seed=s.seed)
    renderer = Renderer(spec, s.image_size, s.supersample)
    placed = renderer.view_spec
    specs = _ring_specs(spec, placed, s)
    try:
        rng = np.random.default_rng(s.seed)
        states, trajectory, time = sample_states(
            renderer,
            s.mode,
            rng,
            n=s.n,
            trajectories=s.trajectories,
            frames=s.frames,
            fps=s.fps,
            max_speed=math.radians(s.max_speed),
        )
        paths = distractor_paths(renderer, s.distractors, trajectory, time, rng) if s.distractors else None
        ids = np.unique(trajectory)
        if s.shard is not None:
            rows = np.flatnonzero(np.isin(trajectory, s.shard.take(ids)))
            part = slice(rows[0], rows[-1] + 1)  # a trajectory's frames are consecutive
            states, trajectory, time = states[part], trajectory[part], time[part]
            paths = None if paths is None else paths[part]
        chunks = [
            (states[i : i + CHUNK], None if paths is None else paths[i : i + CHUNK])
            for i in range(0, len(states), CHUNK)
        ]
        with contextlib.ExitStack() as stack:
            renderers = [renderer] + [
                stack.enter_context(contextlib.closing(Renderer(sp, s.image_size, s.supersample))) for sp in specs[1:]
            ]
            store = _store_arguments(s, spec, renderers, placed, view)
            if s.workers > 1:
                pools = [
                    stack.enter_context(contextlib.closing(RenderPool(s.workers, sp, s.image_size, s.supersample)))
                    for sp in specs
                ]
                results = zip(*(pool.imap(chunks) for pool in pools))
            else:
                results = (tuple(_render_all(r, c) for r in renderers) for c in chunks)
            with StoreWriter(out, **store) as writer:
                extent = _write_chunks(writer, chunks, results, trajectory, time, s, progress)
                path = writer.close(assign_splits(trajectory, split_sizes, s.seed, ids))
            _warn_if_small(extent.summary())
            return path
    finally:
        renderer.close()


def _store_arguments(s: GenerateSettings, spec: SceneSpec, renderers: list[Renderer], placed: View, view) -> dict:
    """StoreWriter's arguments for the rendered store, cam0's renderer first."""
    renderer = renderers[0]
    return {
        "joint_names": renderer.joint_names,
        "image_size": s.image_size,
        "robot": _robot_name(spec, s),
        "source": _source(s, renderer, placed, view),
        "fps": 0.0 if s.mode == "uniform" else s.fps,
        "masks": True,
        "depth": s.depth,
        "camera_intrinsics": renderer.intrinsics(),
        "camera_extrinsics": renderer.extrinsics(),
        "shard": None if s.shard is None else s.shard.attribute(s.splits, s.seed),
        **_more_cameras(renderers),
    }


def _robot_name(spec: SceneSpec, s: GenerateSettings) -> str:
    robot = Path(spec.robots[0].urdf).stem if s.scene == "urdf" else "kuka_iiwa"
    return f"{len(spec.robots)}x {robot}" if len(spec.robots) > 1 else robot


def camera_ring(view: View, count: int, step: float | None = None) -> list[View]:
    """``view`` and ``count - 1`` more, turned about the vertical through its target by equal
    steps of ``step`` degrees (default 360 / count): cameras that see the robot from around it."""
    eye, target = np.array(view.eye), np.array(view.target)
    step = 360.0 / count if step is None else step
    views = []
    for i in range(count):
        a = math.radians(step * i)
        turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        views.append(View(tuple((target + turn @ (eye - target)).tolist()), view.target, view.fov))
    return views


def _ring_specs(spec: SceneSpec, placed: View, s: GenerateSettings) -> list[SceneSpec]:
    """Each camera's scene, placed (so that workers skip the placing), cam0's first."""
    ring = camera_ring(placed, s.cameras, s.camera_step)
    return [dataclasses.replace(spec, eye=v.eye, target=v.target, fov=v.fov) for v in ring]


def _more_cameras(renderers: list[Renderer]) -> dict:
    """StoreWriter's camera arguments for a ring of more than one camera, cam0 first."""
    if len(renderers) == 1:
        return {}
    return {
        "camera_name": "cam0",
        "cameras": [
            Camera(f"cam{i}", r.size, r.intrinsics(), r.extrinsics()) for i, r in enumerate(renderers) if i > 0
        ],
    }


def _source(s: GenerateSettings, renderer: Renderer, placed: View, view: View | None) -> dict:
    """The store's ``source``: how it was rendered, the camera and the joints' sampled ranges."""
    return {
        "generator": "perceptcore data generate",
        "perceptcore": version("perceptcore"),
        "pybullet": version("pybullet"),
        "scene": s.scene,
        "mode": s.mode,
        "occluder": s.occluder,
        "size": s.image_size,
        "seed": s.seed,
        "splits": s.splits,
        "depth": s.depth,
        "urdf": s.urdf,
        "joints": s.joints,
        "supersample": s.supersample,
        "distractors": s.distractors,
        **({"cameras": s.cameras} if s.cameras > 1 else {}),
        **({"camera_step": s.camera_step} if s.cameras > 1 and s.camera_step is not None else {}),
        "camera": {**placed.to_dict(), "placed": "scene" if s.scene != "urdf" else "given" if view else "framed"},
        "joint_ranges": {
            name: [float(lo), float(hi)] for name, lo, hi in zip(renderer.joint_names, renderer.low, renderer.high)
        },
        "unlimited_joints": renderer.unlimited,
        **(
            {"n": s.n}
            if s.mode == "uniform"
            else {"trajectories": s.trajectories, "frames": s.frames, "fps": s.fps, "max_speed_deg": s.max_speed}
        ),
    }


def _write_chunks(writer: StoreWriter, chunks, results, trajectory, time, s: GenerateSettings, progress) -> RobotExtent:
    """Appends each rendered chunk (every camera's) to the store; returns how much of the first
    camera's frames the robot covers."""
    extent = RobotExtent()
    total = sum(len(chunk) for chunk, _ in chunks)
    with progress_bar(total=total, unit="frame", desc=f"render {s.scene} {s.mode}", enabled=progress) as bar:
        start = 0
        for (chunk, _), ((rgb, masks, dep), *more) in zip(chunks, results):
            extent.add(masks)
            stop = start + len(chunk)
            batch = {
                "images": rgb,
                "states": chunk.astype(np.float32),
                "trajectory": trajectory[start:stop],
                "time": time[start:stop],
                "masks": masks,
            }
            if s.depth:
                batch["depth"] = dep
            views = {
                f"cam{i}": {"images": r, "masks": m, **({"depth": d} if s.depth else {})}
                for i, (r, m, d) in enumerate(more, start=1)
            }
            writer.append(views=views, **batch)
            bar.update(len(chunk))
            start = stop
    return extent
