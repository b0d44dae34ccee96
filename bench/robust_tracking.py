"""Tracking through distractors: each method, Gaussian and robust, on clean and occluded footage.

The footage is a store's test trajectories (smooth ones, with robot masks) at any size (the
tracker resizes each frame to the model's). The occluded footage is either ``--busy``, the same
trajectories rendered with ``data generate --distractors N`` (the same command otherwise: the
states are the same), its occluded frames those where distractors cover at least
``--min-cover`` of the robot's pixels; or, without it, the clean
frames with a box of a random colour crossing the robot's bounding box in the middle third of
each trajectory, sized to cover ``--cover`` of the robot's pixels on average (on the masks). Each
method tracks the clean and the occluded frames through :class:`perceptcore.Tracker`: the
inverse CNN, the EKF and the hybrid, the last two also with ``robust`` (``--dof``, by default
that of ``track --robust``; ``--inverse-power``, the robust hybrid's
``tracking.filters.ROBUST_INVERSE_POWER``). Reported per joint: RMSE in degrees over the whole
trajectory and over the occluded frames alone, the share of joint estimates within 2 std of the
truth (about 0.95 where the std is honest), how often the track restarted from the inverse CNN,
and frames/s. The anchor for the robust update's cost is the
same method without it on the clean footage.

    python bench/robust_tracking.py --model robot.pcm --data test.h5 [--busy busy.h5 | --cover 0.3] \
        [--methods "ekf robust,hybrid robust"]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import perceptcore
from perceptcore import data
from perceptcore.tracking import filters
from perceptcore.tracking.filters import ROBUST_PIXEL_DOF
from perceptcore.training.loop import cpu_name

METHODS = ["inverse", "ekf", "ekf robust", "hybrid", "hybrid robust"]


def occlude(images: np.ndarray, masks: np.ndarray, cover: float, rng: np.random.Generator):
    """The frames with a box crossing the robot in their middle third; (frames, occluded [T],
    the robot pixel share the box covers on the occluded frames)."""
    T = len(images)
    out, occluded, shares = images.copy(), np.zeros(T, bool), []
    robot = masks == 1
    ys, xs = np.nonzero(robot.any(0))
    if len(ys) == 0:
        return out, occluded, 0.0
    top, bottom, left, right = ys.min(), ys.max(), xs.min(), xs.max()
    side = max(2, int(round(np.sqrt(cover * robot.sum((1, 2)).mean()) * 1.6)))
    colour = rng.integers(0, 256, 3)
    start, stop = T // 3, 2 * T // 3
    y = int(rng.integers(top, max(top + 1, bottom - side + 1)))
    for t in range(start, stop):
        x = int(left + (right - left) * (t - start) / max(stop - start - 1, 1)) - side // 2
        x0, y0 = max(x, 0), max(y, 0)
        out[t, y0 : y + side, x0 : x + side] = colour
        occluded[t] = True
        shares.append(robot[t, y0 : y + side, x0 : x + side].sum() / max(robot[t].sum(), 1))
    return out, occluded, float(np.mean(shares)) if shares else 0.0


def track(model, method, robust, frames, times):
    """(estimates [T, n], their std [T, n], frames/s, the frames where the track restarted)."""
    tracker = perceptcore.Tracker(model, method, robust=robust)
    started = time.perf_counter()
    out = [tracker.update(f, t) for f, t in zip(frames, times)]
    fps = len(frames) / (time.perf_counter() - started)
    return np.stack([e.x for e in out]), np.stack([e.std for e in out]), fps, tracker.reinitialisations


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="a model file with a forward and an inverse model")
    p.add_argument("--data", required=True, help="a store of smooth test trajectories with masks")
    p.add_argument("--busy", help="the same trajectories rendered with --distractors")
    p.add_argument("--cover", type=float, default=0.3, help="share of the robot's pixels the box covers")
    p.add_argument("--min-cover", type=float, default=0.1, help="with --busy: a frame is occluded from this cover on")
    p.add_argument("--dof", type=float, default=ROBUST_PIXEL_DOF, help="the robust Student-t's degrees of freedom")
    p.add_argument(
        "--inverse-power",
        type=float,
        default=filters.ROBUST_INVERSE_POWER,
        help="the robust hybrid widens joint j's inverse noise by kept_j ** -this",
    )
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"which of {', '.join(repr(m) for m in METHODS)} to run, comma-separated",
    )
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    methods = [m.strip() for m in args.methods.split(",")]
    if unknown := [m for m in methods if m not in METHODS]:
        p.error(f"unknown methods {unknown}; choose from {METHODS}")
    filters.ROBUST_INVERSE_POWER = args.inverse_power
    model = perceptcore.load(args.model)
    store = data.open(args.data)
    busy = data.open(args.busy) if args.busy else None
    if busy is not None and not (len(busy) == len(store) and np.array_equal(busy.states, store.states)):
        raise SystemExit(f"{args.busy} does not hold the states of {args.data}")
    if not store.has_masks:
        raise SystemExit(f"{args.data} has no masks to place the distractor by")
    rng = np.random.default_rng(args.seed)
    rows: dict[str, dict] = {}
    shares = []
    for traj in sorted(set(store.trajectory.tolist())):
        items = np.flatnonzero(store.trajectory.numpy() == traj)
        images = store.images(items).numpy()
        masks = np.stack([store[int(i)]["mask"].numpy() for i in items])
        truth, times = store.states[items].double().numpy(), store.time[items].numpy()
        if busy is None:
            occluded_frames, occluded, share = occlude(images, masks, args.cover, rng)
        else:
            occluded_frames = busy.images(items).numpy()
            robot = masks == 1
            covered = (robot & np.stack([busy[int(i)]["mask"].numpy() == 3 for i in items])).sum((1, 2))
            fraction = covered / np.maximum(robot.sum((1, 2)), 1)
            occluded = fraction >= args.min_cover
            share = float(fraction[occluded].mean()) if occluded.any() else 0.0
            print(
                f"trajectory {traj}: {occluded.sum()} of {len(items)} frames covered >= {args.min_cover:.0%}, "
                f"{share:.0%} on average there, {fraction.max():.0%} at most"
            )
        shares.append(share)
        for name in methods:
            method, robust = name.split()[0], args.dof if name.endswith("robust") else None
            for footage, frames in (("clean", images), ("distractor", occluded_frames)):
                estimates, std, fps, restarts = track(model, method, robust, frames, times)
                row = rows.setdefault(
                    f"{name}|{footage}", {"errors": [], "occluded": [], "within": [], "fps": [], "restarts": 0}
                )
                row["restarts"] += len(restarts)
                row["errors"].append(estimates - truth)
                row["within"].append(np.abs(estimates - truth) <= 2 * std)
                row["occluded"].append((estimates - truth)[occluded] if footage == "distractor" else estimates[:0])
                row["fps"].append(fps)
    names = model.joint_names
    what = f"{args.busy}'s distractors" if busy is not None else "a box"
    print(f"{args.model} on {args.data}: {what} over {100 * np.mean(shares):.0f}% of the robot's pixels on the")
    print(f"occluded frames; {cpu_name()}\n")
    print(
        "| method | footage | RMSE per joint (deg) | RMSE, occluded frames (deg) | within 2 std | restarts | frames/s |"
    )
    print("|---|---|---|---|---:|---:|---:|")
    results = {}
    for key, row in rows.items():
        method, footage = key.split("|")
        rmse = np.degrees(np.sqrt(np.mean(np.concatenate(row["errors"]) ** 2, 0)))
        occl = np.concatenate(row["occluded"])
        hidden = np.degrees(np.sqrt(np.mean(occl**2, 0))) if len(occl) else None
        fps = float(np.mean(row["fps"]))
        within = float(np.concatenate(row["within"]).mean())
        hidden_text = ", ".join(f"{v:.2f}" for v in hidden) if hidden is not None else ""
        rmse_text = ", ".join(f"{v:.2f}" for v in rmse)
        print(f"| {method} | {footage} | {rmse_text} | {hidden_text} | {within:.2f} | {row['restarts']} | {fps:.0f} |")
        results[key] = {
            "rmse_deg": rmse.tolist(),
            "occluded_rmse_deg": None if hidden is None else hidden.tolist(),
            "within_2_std": within,
            "restarts": row["restarts"],
        }
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"joints": names, "cover": float(np.mean(shares)), "rows": results}, f, indent=2)


if __name__ == "__main__":
    main()
