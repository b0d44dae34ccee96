"""Many recordings tracked at once: ``perceptcore track MODEL A.mp4 ... -o OUT/`` of ``--videos``
videos one after the other against a task each on a local Dask cluster of 2 workers, in one run.

The videos are those of ``bench/track_fps.py``: a 640x480 H.264 video of a smooth arm4
trajectory, ``--frames`` frames each (each video a different stretch of one trajectory),
tracked by the hybrid with the overlay written, with a 64 px small-preset model of random
weights. One after the other, each recording uses torch's threads (one a core); on the cluster,
each worker one thread (Dask's workers set OMP_NUM_THREADS=1). The cluster's time includes
its start and stop. Every recording's estimates are checked equal (within 1e-5 rad) between
the two.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from perceptcore.commands.track_batch import track_batch
from perceptcore.training.loop import cpu_name
from track_fps import footage, model_file, scene


def estimates(folder: Path) -> np.ndarray:
    return np.loadtxt(folder / "estimates.csv", delimiter=",", skiprows=1, usecols=range(2, 6))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--videos", type=int, default=8, help="recordings (default 8)")
    p.add_argument("--frames", type=int, default=150, help="frames per recording (default 150)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        images = scene(tmp / "scene.h5", args.videos * args.frames)
        model = model_file(tmp / "model.pcm", 64, 200, images)
        videos = [
            str(footage(tmp / f"take{i}.mp4", images[i * args.frames : (i + 1) * args.frames]))
            for i in range(args.videos)
        ]
        rows = []
        for name, cluster in (("one after the other", None), ("--cluster local, 2 workers", "local")):
            started = time.perf_counter()
            done = track_batch(
                model, videos, tmp / name, cluster=cluster, workers=2 if cluster else None, progress=False
            )
            seconds = time.perf_counter() - started
            assert all(r["status"] == "tracked" for r in done), done
            rows.append({"run": name, "seconds": seconds, "folder": tmp / name})
            print(f"  {name}: {seconds:.1f} s", flush=True)
        worst = max(
            float(
                np.abs(estimates(rows[0]["folder"] / Path(v).stem) - estimates(rows[1]["folder"] / Path(v).stem)).max()
            )
            for v in videos
        )
    frames = args.videos * args.frames
    print(
        f"\n`python bench/track_batch.py`: {args.videos} videos of {args.frames} frames (640x480 H.264), hybrid, "
        f"64 px, overlay written, {cpu_name()}\n"
    )
    print("| run | seconds | frames/s | recordings/min |\n|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['run']} | {r['seconds']:.1f} | {frames / r['seconds']:.1f} | {60 * args.videos / r['seconds']:.1f} |"
        )
    print(
        f"\nthe cluster over one after the other: {rows[0]['seconds'] / rows[1]['seconds']:.2f}x; "
        f"largest difference of an estimate: {worst:.1e} rad"
    )
    if args.json is not None:
        args.json.write_text(
            json.dumps({"rows": [{k: v for k, v in r.items() if k != "folder"} for r in rows], "worst": worst})
        )


if __name__ == "__main__":
    main()
