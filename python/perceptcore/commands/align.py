"""``perceptcore align``: the clock between a camera and its joint log, from the images.

A camera's frames reach the log late (a latency of a few frames is usual, and LeRobot stamps
frames at ``frame_index / fps``, not at capture), so a frame stamped t shows the robot as the
log had it at t - d. The offset d is estimated on a store's split with a model file:

- ``--using inverse`` (the default): the inverse CNN's estimate z_i of each frame against the
  joint log interpolated at t_i - d; the cost of d is the mean over frames of
  (z_i - x(t_i - d))ᵀ R⁻¹ (z_i - x(t_i - d)), R the CNN's error covariance from the model file.
- ``--using forward``: the forward model's prediction at x(t_i - d) against each frame, by the
  mean squared pixel error.

Each candidate d on a grid of ``--step`` seconds within +-``--max-lag`` is judged on the same
frames (those whose t_i - d stays inside their trajectory for every d); the estimate is the grid
minimum refined by a parabola through it and its neighbours, its uncertainty the standard
deviation of that estimate over bootstrap resamplings of the trajectories. Import again with
``--time-offset d`` and retrain: models trained on misaligned pairs learnt part of the lag
themselves, so the first estimate can fall short of the whole offset (docs/results.md measures
by how much).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import progress_bar, results_folder, write_results
from ..data import open as open_dataset
from ..settings import SettingError, seed_setting, setting, size_text, to_dict

USING = ("inverse", "forward")


@dataclass(frozen=True)
class AlignSettings:
    """What ``perceptcore align`` compares (see the module docstring)."""

    data: str = setting(help="the store whose frames and joint log are compared", metavar="DATA.h5")
    split: str = setting("test", "the split compared: trajectories the models never saw")
    using: str = setting(
        "inverse",
        "inverse: the CNN's estimates against the log; forward: predictions against the frames",
        choices=USING,
    )
    max_lag: float = setting(0.5, "the largest offset tried either way, seconds", metavar="SECONDS")
    step: float | None = setting(None, "the grid's step in seconds (default a quarter of a frame)", metavar="SECONDS")
    max_frames: int = setting(3000, "frames compared at most, evenly spread over the split")
    bootstrap: int = setting(200, "bootstrap resamplings of the trajectories for the uncertainty")
    seed: int = seed_setting("the bootstrap")

    def __post_init__(self) -> None:
        if self.using not in USING:
            raise SettingError(f"`using` must be inverse or forward, got {self.using!r}")
        if not (math.isfinite(self.max_lag) and 0 < self.max_lag <= 5):
            raise SettingError(f"`max_lag` must be in (0, 5] seconds, got {self.max_lag}")
        if self.step is not None and not (math.isfinite(self.step) and 0 < self.step <= self.max_lag):
            raise SettingError(f"`step` must be in (0, `max_lag`], got {self.step}")
        if self.max_frames < 10 or self.bootstrap < 1:
            raise SettingError(
                f"`max_frames` must be >= 10 and `bootstrap` >= 1, got {self.max_frames} and {self.bootstrap}"
            )


@dataclass
class Trajectory:
    """One trajectory's frame rows of the store, their times [m] and logged states [m, n], and
    which of them are compared (positions [c]: those whose time moved by up to --max-lag either
    way stays inside the trajectory, perhaps thinned); the log keeps every row."""

    rows: np.ndarray
    times: np.ndarray
    states: np.ndarray
    compared: np.ndarray

    def at(self, times: np.ndarray) -> np.ndarray:
        """The log linearly interpolated at ``times`` (inside the trajectory)."""
        return np.stack([np.interp(times, self.times, column) for column in self.states.T], axis=1)


def trajectories(times: np.ndarray, states: np.ndarray, trajectory: np.ndarray, max_lag: float) -> list[Trajectory]:
    """The split's trajectories, each comparing the frames whose time moved by up to ``max_lag``
    either way stays inside it; trajectories with fewer than two such frames are dropped."""
    out = []
    for ident in np.unique(trajectory):
        rows = np.flatnonzero(trajectory == ident)
        rows = rows[np.argsort(times[rows], kind="stable")]
        t = times[rows]
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            continue
        inside = np.flatnonzero((t - max_lag >= t[0]) & (t + max_lag <= t[-1]))
        if len(inside) >= 2:
            out.append(Trajectory(rows, t, states[rows].astype(np.float64), inside))
    return out


def refine(lags: np.ndarray, cost: np.ndarray) -> float:
    """The lag of the least cost, moved to the vertex of the parabola through it and its
    neighbours where it has both."""
    i = int(np.argmin(cost))
    if 0 < i < len(lags) - 1:
        a, b, c = cost[i - 1], cost[i], cost[i + 1]
        curvature = a - 2 * b + c
        if curvature > 0:
            return float(lags[i] + 0.5 * (a - c) / curvature * (lags[1] - lags[0]))
    return float(lags[i])


def lag_costs(parts: list[Trajectory], lags: np.ndarray, cost, progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """(summed cost [trajectories, lags], frames [trajectories]): ``cost(rows, states)`` gives each
    compared frame's cost [len(rows)] with the log at ``states``."""
    sums = np.zeros((len(parts), len(lags)))
    counts = np.zeros(len(parts))
    bar = progress_bar(total=len(parts) * len(lags), unit="lag", desc="align", enabled=progress)
    with bar:
        for j, part in enumerate(parts):
            rows, t = part.rows[part.compared], part.times[part.compared]
            counts[j] = len(rows)
            for k, lag in enumerate(lags):
                sums[j, k] = float(np.sum(cost(rows, part.at(t - lag))))
                bar.update()
    return sums, counts


def estimate_offset(sums: np.ndarray, counts: np.ndarray, lags: np.ndarray, bootstrap: int, seed: int) -> dict:
    """The offset of the least mean cost over all trajectories and its bootstrap std."""
    mean = sums.sum(0) / counts.sum()
    best = refine(lags, mean)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(bootstrap):
        pick = rng.integers(0, len(counts), len(counts))
        draws.append(refine(lags, sums[pick].sum(0) / counts[pick].sum()))
    return {"offset_s": best, "std_s": float(np.std(draws)), "cost": mean.tolist()}


def align(
    model_path: str | Path, settings: AlignSettings, output: str | Path | None = None, *, progress: bool = True
) -> dict:
    """Estimates the offset of a store's frames against its joint log (see the module docstring);
    with ``output``, writes ``align.json``, ``align.md`` and ``align.png`` (the cost over the lags)."""
    from ..modelfile import load

    model = load(model_path)
    store = open_dataset(settings.data, split=settings.split, camera=model.camera)
    if store.image_size != model.image_size or store.joint_names != model.joint_names:
        raise ValueError(
            f"{settings.data!r} has joints {', '.join(store.joint_names)} at {size_text(store.image_size)}; "
            f"the model file {str(model_path)!r} takes {', '.join(model.joint_names)} at {size_text(model.image_size)}"
        )
    if settings.using == "forward" and model.forward is None:
        raise SettingError(f"`using` forward needs a forward model; {str(model_path)!r} has none")
    if settings.using == "inverse" and model.inverse is None:
        raise SettingError(f"`using` inverse needs an inverse model; {str(model_path)!r} has none")
    fps = store.fps
    if not fps > 0:
        raise ValueError(f"{settings.data!r} has no frame rate; the offset needs frame times")
    parts = trajectories(store.time.numpy(), store.states.numpy(), store.trajectory.numpy(), settings.max_lag)
    if not parts:
        raise SettingError(
            f"no trajectory of split {settings.split!r} of {settings.data!r} is longer than twice `max_lag` "
            f"({settings.max_lag:g} s)"
        )
    total = sum(len(p.compared) for p in parts)
    if total > settings.max_frames:  # every k-th compared frame of each trajectory, k the same for all
        every = math.ceil(total / settings.max_frames)
        for p in parts:
            p.compared = p.compared[::every]
    step = settings.step or 0.25 / fps
    lags = np.arange(-round(settings.max_lag / step), round(settings.max_lag / step) + 1) * step
    # Each compared frame is read (and the inverse CNN run on it) once, for every lag.
    compared = np.unique(np.concatenate([p.rows[p.compared] for p in parts]))
    images = store.images(compared)
    if settings.using == "inverse":
        z, covariance = model.inverse_estimates(images)
        z, weights = z.numpy(), torch.linalg.inv(covariance).numpy()

        def cost(rows, states):
            at = np.searchsorted(compared, rows)
            e = z[at] - states
            return np.einsum("ti,tij,tj->t", e, weights[at], e)

    else:

        def cost(rows, states):
            observed = images[np.searchsorted(compared, rows)].permute(0, 3, 1, 2).float().div(255)
            predicted = model.forward.predict(torch.from_numpy(states).float())
            return (observed - predicted).pow(2).flatten(1).mean(1).numpy()

    sums, counts = lag_costs(parts, lags, cost, progress)
    result = estimate_offset(sums, counts, lags, settings.bootstrap, settings.seed)
    result.update(
        {
            "command": "perceptcore align",
            "model": str(model_path),
            "fps": fps,
            "offset_frames": result["offset_s"] * fps,
            "std_frames": result["std_s"] * fps,
            "lags_s": lags.tolist(),
            "trajectories": len(parts),
            "frames": int(counts.sum()),
            "settings": to_dict(settings),
        }
    )
    if output is not None:
        with results_folder(output) as folder:
            write_results(folder, "align", result, _markdown(result))
            _plot(folder / "align.png", result)
    return result


def describe(result: dict) -> str:
    """One line: the offset in seconds and frames, with its std."""
    return (
        f"frames lag the joint log by {result['offset_s']:+.4f} s ± {result['std_s']:.4f} s "
        f"({result['offset_frames']:+.2f} ± {result['std_frames']:.2f} frames at {result['fps']:g} fps; "
        f"{result['settings']['using']} model, {result['frames']} frames of {result['trajectories']} trajectories)"
    )


def _markdown(result: dict) -> str:
    return "\n".join(
        [
            "| offset (s) | std (s) | offset (frames) | std (frames) | model | frames | trajectories |",
            "|---:|---:|---:|---:|---|---:|---:|",
            f"| {result['offset_s']:+.4f} | {result['std_s']:.4f} | {result['offset_frames']:+.2f} | "
            f"{result['std_frames']:.2f} | {result['settings']['using']} | {result['frames']} | {result['trajectories']} |",
            "",
        ]
    )


def _plot(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from .._io import atomic_output

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(np.asarray(result["lags_s"]) * 1000, result["cost"], color="black", lw=1.2)
    ax.axvline(result["offset_s"] * 1000, color="tab:red", lw=1, ls="--", label=f"{result['offset_s'] * 1000:+.1f} ms")
    ax.set_xlabel("offset d (ms): frame at t shows the log at t - d", fontsize=8)
    ax.set_ylabel("mean cost", fontsize=8)
    ax.legend(fontsize=8)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
