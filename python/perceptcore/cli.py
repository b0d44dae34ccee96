"""The ``perceptcore`` command line. Each subcommand is a thin layer over the Python API.

User errors (a bad argument, a missing file, topic or column, a corrupt input) print one line
``perceptcore: error: ...`` and exit with status 1, without a traceback, and so does any other
exception (``--debug`` or PERCEPTCORE_DEBUG=1 shows its traceback instead); Ctrl-C exits with
130, a closed output pipe quietly. Outputs are written to a temporary file and renamed at the
end, so a failed command leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from importlib.metadata import version

from ._io import PROGRESS_VARIABLE
from .commands.track import TrackSettings
from .data.lerobot import LeRobotSettings
from .data.sim import GenerateSettings
from .data.splits import DEFAULT_SPLITS
from .settings import add_arguments, from_args, image_size, names, size_text
from .tracking.filters import MIN_GAMMA

USER_ERRORS = (ValueError, TypeError, OSError)
DEBUG_VARIABLE = "PERCEPTCORE_DEBUG"
SIZE_HELP = (
    "a side (a square) or width x height, e.g. 80x60; frames are cut to its aspect ratio "
    "(default: 64 wide at the camera's aspect ratio, 64x48 for 640x480)"
)
OFFSET_HELP = "seconds by which the frames lag the joint log (perceptcore align estimates it; default 0)"


def _add_data(commands: argparse._SubParsersAction) -> None:
    data = commands.add_parser("data", help="make, import and inspect datasets (HDF5 stores)")
    sub = data.add_subparsers(dest="action", required=True, metavar="ACTION")

    g = sub.add_parser("generate", help="render a simulated PyBullet dataset")
    add_arguments(g, GenerateSettings)
    g.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    r = sub.add_parser("import-rosbag", help="import ROS1 or ROS2 bags (no ROS install needed)")
    r.add_argument("bags", nargs="+", metavar="BAG")
    r.add_argument("--image-topic", required=True)
    r.add_argument("--joint-topic", required=True)
    r.add_argument("--joints", type=names, required=True, help="joint names, comma separated")
    r.add_argument("--size", type=image_size, default=None, help=SIZE_HELP, metavar="SIZE")
    r.add_argument("--time-offset", type=float, default=0.0, metavar="SECONDS", help=OFFSET_HELP)
    r.add_argument("--max-gap", type=float, default=0.1, help="seconds (default 0.1)")
    r.add_argument("--robot", default="unknown", help="robot name stored in the file")
    r.add_argument("--splits", default=DEFAULT_SPLITS)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    v = sub.add_parser("import-video", help="import a video and a CSV joint log")
    v.add_argument("video", metavar="VIDEO")
    v.add_argument("--csv", required=True)
    v.add_argument("--joints", type=names, required=True, help="joint columns, comma separated")
    v.add_argument("--time-column", default="time")
    v.add_argument("--video-start", type=float, default=0.0, help="time of the first frame on the CSV's clock")
    v.add_argument("--fps", type=float, default=None, help="frame rate, if the file does not say")
    v.add_argument("--size", type=image_size, default=None, help=SIZE_HELP, metavar="SIZE")
    v.add_argument("--time-offset", type=float, default=0.0, metavar="SECONDS", help=OFFSET_HELP)
    v.add_argument("--max-gap", type=float, default=0.1)
    v.add_argument("--robot", default="unknown")
    v.add_argument("--splits", default=DEFAULT_SPLITS)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    le = sub.add_parser("import-lerobot", help="import a LeRobot dataset (v2.0, v2.1 or v3.0) from its folder")
    le.add_argument("root", metavar="DIR", help="the dataset's folder (with meta/info.json)")
    add_arguments(le, LeRobotSettings)
    le.add_argument("-o", "--output", required=True, metavar="OUT.h5")

    i = sub.add_parser("info", help="counts, splits, joint ranges and size of a dataset")
    i.add_argument("file", metavar="FILE")
    i.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("preview", help="a PNG contact sheet of a dataset's frames")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--split", default=None)
    p.add_argument("--count", type=int, default=16)
    p.add_argument("-o", "--output", required=True, metavar="grid.png")


def _print_info(summary: dict) -> None:
    print(
        f"{summary['path']}: {summary['frames']} frames, {summary['trajectories']} trajectories, "
        f"{size_text(summary['image_size'])}, robot {summary['robot']}, fps {summary['fps']:g}, schema {summary['schema_version']}"
    )
    if summary["optional"]:
        print(f"  also: {', '.join(summary['optional'])}")
    for name, split in summary["splits"].items():
        print(f"  split {name:<9} {split['frames']:>8} frames {split['trajectories']:>7} trajectories")
    unlimited = summary["source"].get("unlimited_joints", [])
    for name, r in summary["joints"].items():
        note = "  (no URDF limits: sampled over +-180 deg)" if name in unlimited else ""
        print(f"  joint {name:<24} [{math.degrees(r['min']):8.2f}, {math.degrees(r['max']):8.2f}] deg{note}")
    extent = summary["robot_extent"]
    if extent is not None:
        print(
            f"  robot: {100 * extent['mean_share']:.1f}% of the pixels on average; its extent spans "
            f"{100 * extent['span']:.0f}% of the frame; it touches the border in "
            f"{100 * extent['frames_touching_border']:.1f}% of the frames"
        )
    camera = summary["source"].get("camera")
    if camera:
        eye, target = (",".join(f"{v:.3f}" for v in camera[key]) for key in ("eye", "target"))
        print(f"  camera: eye {eye}, target {target}, fov {camera['fov']:g} deg ({camera.get('placed', 'given')})")
    print(f"  source: {json.dumps(summary['source'], sort_keys=True)}")


def _run_data(args: argparse.Namespace) -> None:
    from . import data

    start = time.perf_counter()
    if args.action == "generate":
        from .data import sim

        path = sim.generate(args.output, from_args(GenerateSettings, args))
        frames = len(data.open(path))  # info would read every mask again
        seconds = time.perf_counter() - start
        print(f"wrote {path}: {frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s)")
    elif args.action == "import-rosbag":
        from .data.rosbag import import_rosbags

        path = import_rosbags(
            args.bags,
            args.output,
            image_topic=args.image_topic,
            joint_topic=args.joint_topic,
            joints=args.joints,
            size=args.size,
            max_gap=args.max_gap,
            time_offset=args.time_offset,
            splits=args.splits,
            seed=args.seed,
            robot=args.robot,
        )
        _print_info(data.info(path))
    elif args.action == "import-video":
        from .data.video import import_video

        path = import_video(
            args.video,
            args.csv,
            args.output,
            joints=args.joints,
            size=args.size,
            time_column=args.time_column,
            video_start=args.video_start,
            time_offset=args.time_offset,
            fps=args.fps,
            max_gap=args.max_gap,
            splits=args.splits,
            seed=args.seed,
            robot=args.robot,
        )
        _print_info(data.info(path))
    elif args.action == "import-lerobot":
        from .data.lerobot import import_lerobot

        _print_info(data.info(import_lerobot(args.root, args.output, from_args(LeRobotSettings, args))))
    elif args.action == "info":
        summary = data.info(args.file)
        print(json.dumps(summary, indent=2)) if args.json else _print_info(summary)
    elif args.action == "preview":
        from .data.preview import preview

        print(f"wrote {preview(args.file, args.output, split=args.split, count=args.count)}")


def _add_train(commands: argparse._SubParsersAction) -> None:
    from .models.config import TrainOptions
    from .training.forward import ForwardSettings
    from .training.inverse import InverseSettings

    train = commands.add_parser("train", help="train a model into a run folder")
    sub = train.add_subparsers(dest="what", required=True, metavar="WHAT")
    f = sub.add_parser("forward", help="a forward model: k-NN-FLOW, DECONV, GAN or 1-NN")
    f.add_argument("--data", required=True, metavar="DATA.h5", help="a store with reference, train and val splits")
    add_arguments(f, ForwardSettings)
    i = sub.add_parser("inverse", help="the inverse CNN (image -> joint state)")
    i.add_argument("--data", required=True, metavar="DATA.h5", help="a store with training splits and a val split")
    add_arguments(i, InverseSettings)
    for p in (f, i):
        add_arguments(p, TrainOptions)
        p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR")
        p.add_argument("-o", "--output", required=True, metavar="RUN_DIR")


def _add_eval_predict(commands: argparse._SubParsersAction) -> None:
    ev = commands.add_parser("eval", help="evaluate trained models")
    sub = ev.add_subparsers(dest="what", required=True, metavar="WHAT")
    f = sub.add_parser("forward", help="mean L1 and RMS pixel error of forward models, and an image grid")
    f.add_argument("runs", nargs="+", metavar="RUN_DIR")
    f.add_argument("--data", required=True, metavar="DATA.h5")
    f.add_argument("--split", default="test")
    f.add_argument(
        "--references",
        default=None,
        metavar="REF.h5",
        help="reference images for k-NN models (default: the data each run was trained on)",
    )
    f.add_argument("--device", default="auto")
    f.add_argument("-o", "--output", required=True, metavar="OUT_DIR")
    i = sub.add_parser("inverse", help="RMSE per joint (degrees) of an inverse model")
    i.add_argument("run", metavar="RUN_DIR")
    i.add_argument("--data", required=True, metavar="DATA.h5")
    i.add_argument("--split", default="test")
    i.add_argument("--device", default="auto")
    i.add_argument("-o", "--output", required=True, metavar="OUT_DIR")
    _add_eval_tracking(sub)

    p = commands.add_parser("predict", help="the predicted video of a trajectory (MP4 and GIF)")
    p.add_argument("run", metavar="RUN_DIR")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--states", metavar="STATES.csv", help="a CSV with a column per joint (radians)")
    source.add_argument("--data", metavar="DATA.h5", help="a store; with --trajectory, shown beside the truth")
    p.add_argument("--trajectory", type=int, default=None)
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default: the data's, or 30)")
    p.add_argument("--references", default=None, metavar="REF.h5")
    p.add_argument("--device", default="auto")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mp4")


def _numbers(unit: str):
    """An argparse type: a comma-separated list of finite numbers (of ``unit``)."""

    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {unit}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: values must be finite numbers of {unit}")
        return values

    return parse


def _add_eval_tracking(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser(
        "tracking",
        help="the paper's tracking protocol on a store's test trajectories: inverse model, "
        "forward-model EKFs from offset priors, hybrid",
    )
    t.add_argument("--inverse", required=True, metavar="RUN", help="an inverse-model run")
    t.add_argument(
        "--forward",
        required=True,
        action="append",
        metavar="RUN",
        help="a forward-model run (k-NN-FLOW, DECONV or GAN); repeat for several",
    )
    t.add_argument("--data", required=True, metavar="TEST.h5", help="a store of test trajectories")
    t.add_argument(
        "--trajectory",
        type=int,
        action="append",
        default=None,
        metavar="ID",
        help="a trajectory to track (repeat for several; default: all)",
    )
    t.add_argument(
        "--offsets", type=_numbers("degrees"), default=[10.0, 20.0], help="EKF prior offsets in degrees (default 10,20)"
    )
    t.add_argument("--rank", type=int, default=16, help="rank of the fitted pixel noise (default 16)")
    t.add_argument("--gamma", type=float, default=MIN_GAMMA, help=f"process noise Q = gamma I (default {MIN_GAMMA:g})")
    t.add_argument("--dt", type=float, default=1.0, help="transition time step (default 1: constant velocity)")
    t.add_argument("--iterations", type=int, default=1, help="linearisations per update (1: EKF, more: iterated EKF)")
    t.add_argument(
        "--blur",
        type=_numbers("pixels"),
        default=[0.0],
        metavar="PIXELS",
        help="EKFs compare images blurred by a Gaussian of this sigma; a list runs each (default 0: none)",
    )
    t.add_argument(
        "--unbounded",
        action="store_true",
        help="let EKF estimates leave the joint range the forward model was trained on (the paper's EKF)",
    )
    t.add_argument(
        "--calibrate",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="scale the pixel noise fitted to val residuals until it is consistent on held-out val frames "
        "(default; --no-calibrate: the residual fit as is)",
    )
    t.add_argument("--device", default="cpu")
    t.add_argument("-o", "--output", required=True, metavar="OUT_DIR")


def _add_export_track(commands: argparse._SubParsersAction) -> None:
    e = commands.add_parser(
        "export", help="run folders into one portable model file, with noise models calibrated on the val split"
    )
    e.add_argument("--forward", metavar="RUN", help="a forward-model run (k-NN-FLOW, DECONV or GAN)")
    e.add_argument("--inverse", metavar="RUN", help="an inverse-model run")
    e.add_argument(
        "--data",
        metavar="STORE.h5",
        help="the store to take references and calibration from (default: the one each run was trained on)",
    )
    e.add_argument("--rank", type=int, default=16, help="rank of the pixel noise (default 16)")
    e.add_argument(
        "--gamma",
        type=float,
        default=None,
        help=f"process noise per frame (default: from the val trajectories, at least {MIN_GAMMA:g})",
    )
    e.add_argument("--device", default="cpu")
    e.add_argument("-o", "--output", required=True, metavar="MODEL.pcm")

    t = commands.add_parser(
        "track", help="joint estimates with uncertainty for a video, image folder, ROS bag, store or live camera"
    )
    t.add_argument("model", metavar="MODEL", help="a model file (perceptcore export)")
    t.add_argument(
        "source",
        metavar="SOURCE",
        nargs="?",
        help="a video file, a folder of PNG/JPEG images, a ROS 1 or 2 bag, or a perceptcore store",
    )
    add_arguments(t, TrackSettings)
    t.add_argument("-o", "--output", required=True, metavar="OUT_DIR")


def _run_export(args: argparse.Namespace) -> None:
    from .commands.export import export_model

    model = export_model(
        args.output,
        forward_run=args.forward,
        inverse_run=args.inverse,
        data=args.data,
        rank=args.rank,
        gamma=args.gamma,
        device=args.device,
    )
    calibration = model.info["calibration"]
    print(f"wrote {args.output}: {model.describe()}")
    if "pixel_noise" in calibration:
        c = calibration["pixel_noise"]
        print(
            f"  pixel noise: rank {c['rank']}, scaled by {c['alpha']:.1f} on held-out val frames; image-only step "
            f"from the truth {_deg(c['truth_step_rms_deg'])} RMS"
        )
    if "inverse_val_rmse_deg" in calibration:
        print(f"  inverse model on val: RMSE {_deg(calibration['inverse_val_rmse_deg'])}")
    print(f"  process noise gamma {model.gamma:.3g}: {calibration['gamma_source']}")
    for method, scale in calibration.get("std_scale", {}).items():
        print(
            f"  {method} std scaled by {min(scale):.2f} to {max(scale):.2f} per joint, to be honest on the val trajectories"
        )
    if "std_scale" not in calibration and model.inverse is not None:
        print("  trackers' std as the filters state it: the val split has no trajectory to check it on")


def _run_track(args: argparse.Namespace) -> None:
    from .commands.track import track

    summary = track(args.model, args.source, args.output, from_args(TrackSettings, args))
    line = (
        f"tracked {summary['frames']} frames ({summary['method']}) at {summary['fps']:.1f} frames/s, "
        f"{summary['reinitialisations']['count']} re-initialisations"
    )
    if summary["rmse_deg"] is not None:
        line += f"; RMSE {_deg(list(summary['rmse_deg'].values()))}, mean {summary['rmse_mean_deg']:.2f}°"
    print(line)
    print(
        f"wrote {args.output}/estimates.csv, summary.json, tracking.png"
        f"{', truth.csv' if summary['truth'] else ''}{', overlay.mp4' if summary['overlay'] == 'overlay.mp4' else ''}"
    )


def _add_align(commands: argparse._SubParsersAction) -> None:
    from .commands.align import AlignSettings

    a = commands.add_parser(
        "align", help="the time offset between a store's frames and its joint log, estimated from the images"
    )
    a.add_argument("model", metavar="MODEL", help="a model file (perceptcore export) trained on the store")
    add_arguments(a, AlignSettings)
    a.add_argument("-o", "--output", metavar="OUT_DIR", help="also write align.json, align.md and align.png here")


def _run_align(args: argparse.Namespace) -> None:
    from .commands.align import AlignSettings, align, describe

    result = align(args.model, from_args(AlignSettings, args), args.output)
    print(describe(result))
    print(f"import the recording again with --time-offset {result['offset_s']:.4f} to pair each frame with its state")


def _add_occlusion(commands: argparse._SubParsersAction) -> None:
    o = commands.add_parser("occlusion", help="occlusion detection from flow symmetry, scored against the simulator")
    o.add_argument("--forward", required=True, metavar="RUN", help="a k-NN-FLOW run")
    o.add_argument("--data", required=True, metavar="DATA.h5", help="a store with val, test and reference splits")
    o.add_argument("--pairs", type=int, default=200, help="state pairs from each of val and test (default 200)")
    o.add_argument("--threshold", type=float, default=None, help="symmetry threshold in pixels (default: tuned on val)")
    o.add_argument(
        "--slack",
        type=int,
        default=None,
        help="pixels of slack in the flow round trip, 0 for the paper's exact check (default: 0 or 1, tuned on val)",
    )
    o.add_argument(
        "--sampling",
        choices=["bilinear", "nearest"],
        default=None,
        help="how the back flow is read where a pixel lands (default: either, tuned on val)",
    )
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--device", default="cpu")
    o.add_argument("-o", "--output", required=True, metavar="OUT_DIR")


def _add_view(commands: argparse._SubParsersAction) -> None:
    v = commands.add_parser("view", help="look at a model or a tracking run live in the browser")
    v.add_argument(
        "target",
        metavar="TARGET",
        help="a model file (perceptcore export), a forward-model run folder, or a track output folder",
    )
    v.add_argument("--footage", metavar="SOURCE", help="with a model file: track this footage and show the run")
    v.add_argument(
        "--robust", action="store_true", help="track --footage as track --robust does and show the pixel weights"
    )
    v.add_argument("--data", metavar="STORE.h5", help="the store to draw test states from (default: the model's own)")
    v.add_argument("--port", type=int, default=8765, help="0: any free port (default 8765)")
    v.add_argument(
        "--host", default="127.0.0.1", help="the address to listen on (default 127.0.0.1: this computer only)"
    )
    v.add_argument("--no-browser", action="store_true", help="print the URL without opening a browser")
    v.add_argument("--device", default="cpu")
    v.add_argument("--verbose", action="store_true", help="log each request to stderr")


def _run_view(args: argparse.Namespace) -> None:
    from .viewer import ViewerServer, open_target

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in [0, 65535], got {args.port}")
    server = ViewerServer(args.host, args.port, args.verbose)  # a port in use fails before any work
    try:
        target = open_target(args.target, footage=args.footage, data=args.data, device=args.device, robust=args.robust)
        server.show(target)
        server.run(browser=not args.no_browser)
    finally:
        server.server_close()


def _add_reproduce(commands: argparse._SubParsersAction) -> None:
    r = commands.add_parser("reproduce", help="every experiment of the paper into DIR/report.md and report.html")
    r.add_argument(
        "--preset",
        choices=["tiny", "small", "paper"],
        default="small",
        help="small: 2 CPU cores, under two hours (default); paper: 256 px, for a GPU; tiny: minutes",
    )
    r.add_argument(
        "--stages",
        type=names,
        default=None,
        help="only these stages or groups (data, train, eval, video, track, occlusion, report)",
    )
    r.add_argument("--device", default="auto")
    r.add_argument(
        "--force", action="store_true", help="write into a folder that holds other files (reproduce's own files only)"
    )
    r.add_argument("-o", "--output", required=True, metavar="DIR")


def _run_reproduce(args: argparse.Namespace) -> None:
    from .experiments.reproduce import reproduce

    done = reproduce(args.output, args.preset, args.stages, device=args.device, force=args.force)
    ran = [name for name, d in done.items() if not d["cached"]]
    print(f"wrote {args.output}/report.md and report.html ({len(ran)} stages run, {len(done) - len(ran)} cached)")


def _add_demo(commands: argparse._SubParsersAction) -> None:
    d = commands.add_parser("demo", help="the paper's Fig. 1 loop from nothing, in minutes: estimate, plan, predict")
    d.add_argument("-o", "--output", default="demo", metavar="DIR", help="where it writes (default ./demo)")
    d.add_argument("--frames", type=int, default=6000, help="frames rendered for training (default 6000)")
    d.add_argument("--size", type=int, default=64, help="image size (default 64)")
    d.add_argument("--minutes", type=float, default=2.5, help="training budget of each model (default 2.5)")
    d.add_argument("--track-frames", type=int, default=150, help="frames of the unseen trajectory (default 150)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--workers", type=int, default=2, help="rendering processes (default 2)")
    d.add_argument(
        "--force", action="store_true", help="write into a folder that holds other files (the demo's own files only)"
    )


def _run_demo(args: argparse.Namespace) -> None:
    from .experiments.demo import DemoOptions, run_demo

    started = time.monotonic()
    options = DemoOptions(
        frames=args.frames,
        size=args.size,
        forward_minutes=args.minutes,
        inverse_minutes=args.minutes,
        track_frames=args.track_frames,
        seed=args.seed,
        workers=args.workers,
    )
    results = run_demo(args.output, options, force=args.force)
    loop = results["loop"]
    print(
        f"\ninverse model: the true state {_deg(loop['true_state_deg'])} was estimated as {_deg(loop['estimate_deg'])}"
    )
    print(
        f"predicted {loop['path_frames']} frames along the planned path: mean L1 {loop['prediction_mean_l1']:.4f} "
        f"against the simulator"
    )
    tracking = results["tracking"]
    print(
        f"tracked {tracking['frames']} frames of an unseen video ({tracking['method']}): RMSE "
        f"{_deg(list(tracking['rmse_deg'].values()))}, {tracking['fps']:.0f} frames/s"
    )
    out = args.output
    print(
        f"wrote {out}/report.md, {out}/demo_robot.pcm, {out}/demo_prediction.mp4 (and .gif, _strip.png), "
        f"{out}/demo_track/ in {time.monotonic() - started:.0f} s"
    )


def _deg(values: list[float]) -> str:
    return "(" + ", ".join(f"{v:.1f}°" for v in values) + ")"


def _run_occlusion(args: argparse.Namespace) -> None:
    from .experiments.occlusion import occlusion_experiment, results_markdown

    results = occlusion_experiment(
        args.forward,
        args.data,
        args.output,
        pairs=args.pairs,
        threshold=args.threshold,
        slack=args.slack,
        sampling=args.sampling,
        seed=args.seed,
        device=args.device,
    )
    print(results_markdown(results))
    print(f"wrote {args.output}/results.md, results.json, occlusion.png")


def _run_eval_tracking(args: argparse.Namespace) -> None:
    from .experiments.eval_tracking import results_markdown, track_experiment

    results = track_experiment(
        args.inverse,
        args.forward,
        args.data,
        args.output,
        trajectories=args.trajectory,
        offsets=tuple(args.offsets),
        rank=args.rank,
        gamma=args.gamma,
        dt=args.dt,
        iterations=args.iterations,
        blurs=tuple(args.blur),
        bounded=not args.unbounded,
        calibrate=args.calibrate,
        device=args.device,
    )
    print(results_markdown(results))
    print(f"wrote {args.output}/results.md, results.json and {len(results['runs'])} plots")


def _run_train(args: argparse.Namespace) -> None:
    from .models.config import TrainOptions

    options = from_args(TrainOptions, args)
    if args.what == "inverse":
        from .training.inverse import InverseSettings, train_inverse

        settings = from_args(InverseSettings, args)
        config = train_inverse(args.output, settings, data=args.data, options=options, resume=args.resume)
    else:
        from .training.forward import ForwardSettings, train_forward

        settings = from_args(ForwardSettings, args)
        config = train_forward(args.output, settings, data=args.data, options=options, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        last = config.history[-1] if config.history else {}
        print(
            f"wrote {args.output}: {config.name}, {config.epoch} epochs, {config.seconds:.0f} s, "
            f"val loss {last.get('val_loss', float('nan')):.5f}"
        )


def _run_eval(args: argparse.Namespace) -> None:
    if args.what == "tracking":
        _run_eval_tracking(args)
        return
    if args.what == "inverse":
        from .training.inverse import evaluate_inverse, inverse_table_markdown

        print(
            inverse_table_markdown(
                evaluate_inverse(args.run, args.data, args.output, split=args.split, device=args.device)
            )
        )
        print(f"wrote {args.output}/table.md, table.json")
        return
    from .commands.eval_forward import evaluate_forward, table_markdown

    table = evaluate_forward(
        args.runs, args.data, args.output, split=args.split, references=args.references, device=args.device
    )
    print(table_markdown(table))
    print(f"wrote {args.output}/table.md, table.json, grid.png")


def _run_predict(args: argparse.Namespace) -> None:
    from .commands.predict import predict_video

    done = predict_video(
        args.run,
        args.output,
        states_csv=args.states,
        data=args.data,
        trajectory=args.trajectory,
        fps=args.fps,
        references=args.references,
        device=args.device,
    )
    print(
        f"wrote {done['video']} and {done['gif']}: {done['frames']} frames of {done['model']}"
        f"{' beside the recorded images' if done['side_by_side'] else ''}; "
        f"predicted at {done['predict_fps']:.1f} frames/s"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="perceptcore", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--debug", action="store_true", help=f"show the traceback of an error (also with {DEBUG_VARIABLE}=1)"
    )
    parser.add_argument("--version", action="version", version=f"perceptcore {version('perceptcore')}")
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (results and errors are still printed); without it, bars are shown "
        f"where stderr is a terminal, or anywhere with {PROGRESS_VARIABLE}=always",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_data(commands)
    _add_train(commands)
    _add_eval_predict(commands)
    _add_export_track(commands)
    _add_align(commands)
    _add_occlusion(commands)
    _add_view(commands)
    _add_demo(commands)
    _add_reproduce(commands)
    return parser


def _quiet_stdout() -> int:
    """After a closed pipe (``perceptcore data info X | head -n 1``): the rest of the output goes
    nowhere, as a Unix tool's would, and the exit status is SIGPIPE's."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 128 + 13


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that it cleans up as after Ctrl-C."""


def _terminate(signum, frame) -> None:
    raise Terminated


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get(DEBUG_VARIABLE, "") not in ("", "0")
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    commands = {
        "data": _run_data,
        "train": _run_train,
        "eval": _run_eval,
        "predict": _run_predict,
        "export": _run_export,
        "track": _run_track,
        "align": _run_align,
        "occlusion": _run_occlusion,
        "view": _run_view,
        "demo": _run_demo,
        "reproduce": _run_reproduce,
    }
    progress = os.environ.get(PROGRESS_VARIABLE)
    if args.quiet:
        os.environ[PROGRESS_VARIABLE] = "never"  # forked workers inherit it
    try:
        return _dispatch(commands[args.command], args, debug)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        if progress is None:
            os.environ.pop(PROGRESS_VARIABLE, None)
        else:
            os.environ[PROGRESS_VARIABLE] = progress


def _dispatch(command, args: argparse.Namespace, debug: bool) -> int:
    """Runs a command; what escapes it becomes one line on stderr and an exit status."""
    try:
        command(args)
        sys.stdout.flush()
    except BrokenPipeError:
        return _quiet_stdout()
    except KeyboardInterrupt as stop:
        if debug:
            raise
        terminated = isinstance(stop, Terminated)
        print(f"perceptcore: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 128 + (signal.SIGTERM if terminated else signal.SIGINT)
    except USER_ERRORS as err:
        if debug:
            raise
        print(f"perceptcore: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # the last resort: one line, not a traceback
        if debug:
            raise
        print(f"perceptcore: error: {type(err).__name__}: {err} (--debug shows the traceback)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
