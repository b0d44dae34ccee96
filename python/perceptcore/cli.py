"""The ``perceptcore`` command line. Each subcommand is a thin layer over the Python API.

User errors (a bad argument, a missing file, topic or column, a corrupt input) print one line
``perceptcore: error: ...`` and exit with status 1, without a traceback; outputs are written to
a temporary file and renamed at the end, so a failed command leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence

from .data.splits import DEFAULT_SPLITS

USER_ERRORS = (ValueError, TypeError, OSError)


def _names(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r} names nothing")
    return names


def _add_data(commands: argparse._SubParsersAction) -> None:
    data = commands.add_parser("data", help="make, import and inspect datasets (HDF5 stores)")
    sub = data.add_subparsers(dest="action", required=True, metavar="ACTION")

    g = sub.add_parser("generate", help="render a simulated PyBullet dataset")
    g.add_argument("--scene", choices=["arm4", "dual6", "urdf"], default="arm4")
    g.add_argument("--occluder", action="store_true", help="add a static box that hides part of the arm")
    g.add_argument("--urdf", help="your robot's URDF (implies --scene urdf)")
    g.add_argument("--joints", type=_names, help="driven joints of --urdf, comma separated")
    g.add_argument("--mode", choices=["uniform", "linear", "smooth"], default="uniform")
    g.add_argument("--n", type=int, default=1000, help="frames, for uniform (default 1000)")
    g.add_argument("--trajectories", type=int, default=10, help="for linear and smooth (default 10)")
    g.add_argument("--frames", type=int, default=450, help="frames per trajectory (default 450)")
    g.add_argument("--fps", type=float, default=30.0)
    g.add_argument("--max-speed", type=float, default=10.0, help="joint speed bound in deg/s (default 10)")
    g.add_argument("--size", type=int, default=64, help="image side in pixels (default 64; the paper's 256)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=1, help="rendering processes")
    g.add_argument("--depth", action="store_true", help="also store depth in metres")
    g.add_argument("--splits", default=DEFAULT_SPLITS, help=f"name=size,... (default {DEFAULT_SPLITS})")
    g.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    r = sub.add_parser("import-rosbag", help="import ROS1 or ROS2 bags (no ROS install needed)")
    r.add_argument("bags", nargs="+", metavar="BAG")
    r.add_argument("--image-topic", required=True)
    r.add_argument("--joint-topic", required=True)
    r.add_argument("--joints", type=_names, required=True, help="joint names, comma separated")
    r.add_argument("--size", type=int, default=64)
    r.add_argument("--max-gap", type=float, default=0.1, help="seconds (default 0.1)")
    r.add_argument("--robot", default="unknown", help="robot name stored in the file")
    r.add_argument("--splits", default=DEFAULT_SPLITS)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    v = sub.add_parser("import-video", help="import a video and a CSV joint log")
    v.add_argument("video", metavar="VIDEO")
    v.add_argument("--csv", required=True)
    v.add_argument("--joints", type=_names, required=True, help="joint columns, comma separated")
    v.add_argument("--time-column", default="time")
    v.add_argument("--video-start", type=float, default=0.0, help="time of the first frame on the CSV's clock")
    v.add_argument("--fps", type=float, default=None, help="frame rate, if the file does not say")
    v.add_argument("--size", type=int, default=64)
    v.add_argument("--max-gap", type=float, default=0.1)
    v.add_argument("--robot", default="unknown")
    v.add_argument("--splits", default=DEFAULT_SPLITS)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    i = sub.add_parser("info", help="counts, splits, joint ranges and size of a dataset")
    i.add_argument("file", metavar="FILE")
    i.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("preview", help="a PNG contact sheet of a dataset's frames")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--split", default=None)
    p.add_argument("--count", type=int, default=16)
    p.add_argument("-o", "--output", required=True, metavar="grid.png")


def _print_info(summary: dict) -> None:
    H, W = summary["image_size"]
    print(f"{summary['path']}: {summary['frames']} frames, {summary['trajectories']} trajectories, "
          f"{H}x{W}, robot {summary['robot']}, fps {summary['fps']:g}, schema {summary['schema_version']}")  # fmt: skip
    if summary["optional"]:
        print(f"  also: {', '.join(summary['optional'])}")
    for name, split in summary["splits"].items():
        print(f"  split {name:<9} {split['frames']:>8} frames {split['trajectories']:>7} trajectories")
    for name, r in summary["joints"].items():
        print(f"  joint {name:<24} [{math.degrees(r['min']):8.2f}, {math.degrees(r['max']):8.2f}] deg")
    print(f"  source: {json.dumps(summary['source'], sort_keys=True)}")


def _run_data(args: argparse.Namespace) -> None:
    from . import data

    start = time.perf_counter()
    if args.action == "generate":
        from .data import sim

        if args.urdf and args.scene != "urdf":
            args.scene = "urdf"
        path = sim.generate(args.output, scene=args.scene, mode=args.mode, n=args.n, trajectories=args.trajectories,
                            frames=args.frames, size=args.size, seed=args.seed, workers=args.workers,
                            occluder=args.occluder, urdf=args.urdf, joints=args.joints, splits=args.splits,
                            max_speed_deg=args.max_speed, fps=args.fps, depth=args.depth)  # fmt: skip
        frames = data.info(path)["frames"]
        seconds = time.perf_counter() - start
        print(f"wrote {path}: {frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s)")
    elif args.action == "import-rosbag":
        from .data.rosbag import import_rosbags

        path = import_rosbags(args.bags, args.output, image_topic=args.image_topic, joint_topic=args.joint_topic,
                              joints=args.joints, size=args.size, max_gap=args.max_gap, splits=args.splits,
                              seed=args.seed, robot=args.robot)  # fmt: skip
        _print_info(data.info(path))
    elif args.action == "import-video":
        from .data.video import import_video

        path = import_video(args.video, args.csv, args.output, joints=args.joints, size=args.size,
                            time_column=args.time_column, video_start=args.video_start, fps=args.fps,
                            max_gap=args.max_gap, splits=args.splits, seed=args.seed, robot=args.robot)  # fmt: skip
        _print_info(data.info(path))
    elif args.action == "info":
        summary = data.info(args.file)
        print(json.dumps(summary, indent=2)) if args.json else _print_info(summary)
    elif args.action == "preview":
        from .data.preview import preview

        print(f"wrote {preview(args.file, args.output, split=args.split, count=args.count)}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="perceptcore", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_data(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        {"data": _run_data}[args.command](args)
    except USER_ERRORS as err:
        print(f"perceptcore: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("perceptcore: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
