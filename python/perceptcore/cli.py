"""The ``perceptcore`` command line. Each subcommand is a thin layer over the Python API.

User errors (a bad argument, a missing file, topic or column, a corrupt input) print one line
``perceptcore: error: ...`` and exit with status 1, without a traceback, and so does any other
exception (``--debug`` or PERCEPTCORE_DEBUG=1 shows its traceback instead); Ctrl-C exits with
130, a closed output pipe quietly. Outputs are written to a temporary file and renamed at the
end, so a failed command leaves nothing behind.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from .settings import SettingError, add_arguments, from_args, size_text

USER_ERRORS = (ValueError, TypeError, OSError)
DEBUG_VARIABLE = "PERCEPTCORE_DEBUG"


def _add_data(commands: argparse._SubParsersAction) -> None:
    from .data.preview import PreviewSettings
    from .data.rosbag import RosbagSettings
    from .data.video import VideoSettings

    data = commands.add_parser("data", help="make, import and inspect datasets (HDF5 stores)")
    sub = data.add_subparsers(dest="action", required=True, metavar="ACTION")
    g = sub.add_parser("generate", help="render a simulated PyBullet dataset")
    add_arguments(g, GenerateSettings)
    r = sub.add_parser("import-rosbag", help="import ROS1 or ROS2 bags (no ROS install needed)")
    r.add_argument("bags", nargs="+", metavar="BAG")
    add_arguments(r, RosbagSettings)
    v = sub.add_parser("import-video", help="import a video and a CSV joint log")
    v.add_argument("videos", nargs="+", metavar="VIDEO", help="a video, or several synchronised ones (a camera each)")
    v.add_argument("--csv", required=True, dest="csv_path", metavar="CSV", help="the joint log")
    add_arguments(v, VideoSettings)
    le = sub.add_parser("import-lerobot", help="import a LeRobot dataset (v2.0, v2.1 or v3.0) from its folder")
    le.add_argument("root", metavar="DIR", help="the dataset's folder (with meta/info.json)")
    add_arguments(le, LeRobotSettings)
    for p in (g, r, v, le):
        p.add_argument("-o", "--output", required=True, metavar="OUT.h5")
    for p in (g, r, le):
        _add_cluster(p)
    m = sub.add_parser("merge", help="join the shards of a store (written with --shard I/N) into one store")
    m.add_argument("shards", nargs="+", metavar="SHARD", help="every shard's file, in any order")
    m.add_argument("-o", "--output", required=True, metavar="OUT.h5")
    i = sub.add_parser("info", help="counts, splits, joint ranges and size of a dataset")
    i.add_argument("file", metavar="FILE")
    i.add_argument("--json", action="store_true", help="print JSON")
    p = sub.add_parser("preview", help="a PNG contact sheet of a dataset's frames")
    p.add_argument("file", metavar="FILE")
    add_arguments(p, PreviewSettings)
    p.add_argument("-o", "--output", required=True, metavar="grid.png")


def _add_cluster(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="make the store in shards on a Dask cluster: its scheduler's address (tcp://host:8786), or "
        "local for a cluster of the local cores, a worker each; the workers must see the output's folder",
    )
    p.add_argument("--shards", type=int, metavar="N", help="with --cluster: how many parts (default: one per worker)")


def _in_shards(args: argparse.Namespace, function, inputs: tuple, settings):
    """The store of ``function(*inputs, out, settings)`` made in shards on the cluster of
    ``--cluster`` (None without it)."""
    if args.cluster is None:
        if args.shards is not None:
            raise ValueError("--shards needs --cluster")
        return None
    from functools import partial

    from .cluster import make_in_shards, run_shard

    if settings.shard is not None:
        raise ValueError("--shard writes one part by hand; --cluster writes every part itself")
    # --workers > 1 sizes a local cluster; each shard renders in its worker's own process.
    workers = getattr(settings, "workers", 1)
    if workers > 1:
        settings = dataclasses.replace(settings, workers=1)
    make = partial(run_shard, function, inputs, settings)
    return make_in_shards(
        make, args.output, address=args.cluster, shards=args.shards, workers=workers if workers > 1 else None
    )


def _print_info(summary: dict) -> None:
    print(
        f"{summary['path']}: {summary['frames']} frames, {summary['trajectories']} trajectories, "
        f"{size_text(summary['image_size'])}, robot {summary['robot']}, fps {summary['fps']:g}, schema {summary['schema_version']}"
    )
    if summary["optional"]:
        print(f"  also: {', '.join(summary['optional'])}")
    cameras = summary.get("cameras", {})
    if len(cameras) > 1:
        for name, camera in cameras.items():
            also = f", {', '.join(camera['optional'])}" if camera["optional"] else ""
            print(f"  camera {name:<10} {size_text(camera['image_size'])}{also}")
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

        settings = from_args(GenerateSettings, args)
        path = _in_shards(args, sim.generate, (), settings) or sim.generate(args.output, settings)
        frames = len(data.open(path))  # info would read every mask again
        seconds = time.perf_counter() - start
        print(f"wrote {path}: {frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s)")
    elif args.action == "import-rosbag":
        from .data.rosbag import RosbagSettings, import_rosbags

        settings = from_args(RosbagSettings, args)
        path = _in_shards(args, import_rosbags, (args.bags,), settings)
        _print_info(data.info(path or import_rosbags(args.bags, args.output, settings)))
    elif args.action == "import-video":
        from .data.video import VideoSettings, import_video

        path = import_video(args.videos, args.csv_path, args.output, from_args(VideoSettings, args))
        _print_info(data.info(path))
    elif args.action == "import-lerobot":
        from .data.lerobot import import_lerobot

        settings = from_args(LeRobotSettings, args)
        path = _in_shards(args, import_lerobot, (args.root,), settings)
        _print_info(data.info(path or import_lerobot(args.root, args.output, settings)))
    elif args.action == "merge":
        from .data.shards import merge

        _print_info(data.info(merge(args.shards, args.output)))
    elif args.action == "info":
        summary = data.info(args.file)
        print(json.dumps(summary, indent=2)) if args.json else _print_info(summary)
    elif args.action == "preview":
        from .data.preview import PreviewSettings, preview

        print(f"wrote {preview(args.file, args.output, from_args(PreviewSettings, args))}")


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
    from .commands.eval_forward import EvalForwardSettings
    from .commands.predict import PredictSettings
    from .experiments.eval_tracking import TrackingSettings
    from .training.loop import EvalSettings

    ev = commands.add_parser("eval", help="evaluate trained models")
    sub = ev.add_subparsers(dest="what", required=True, metavar="WHAT")
    f = sub.add_parser("forward", help="mean L1 and RMS pixel error of forward models, and an image grid")
    f.add_argument("runs", nargs="+", metavar="RUN_DIR")
    f.add_argument("--data", required=True, metavar="DATA.h5")
    add_arguments(f, EvalForwardSettings)
    i = sub.add_parser("inverse", help="RMSE per joint (degrees) of an inverse model")
    i.add_argument("run", metavar="RUN_DIR")
    i.add_argument("--data", required=True, metavar="DATA.h5")
    add_arguments(i, EvalSettings)
    t = sub.add_parser(
        "tracking",
        help="the paper's tracking protocol on a store's test trajectories: inverse model, "
        "forward-model EKFs from offset priors, hybrid",
    )
    t.add_argument("--inverse", required=True, dest="inverse_run", metavar="RUN", help="an inverse-model run")
    t.add_argument(
        "--forward",
        required=True,
        action="append",
        dest="forward_runs",
        metavar="RUN",
        help="a forward-model run (k-NN-FLOW, DECONV or GAN); repeat for several",
    )
    t.add_argument("--data", required=True, metavar="TEST.h5", help="a store of test trajectories")
    add_arguments(t, TrackingSettings)
    for parser in (f, i, t):
        parser.add_argument("-o", "--output", required=True, metavar="OUT_DIR")

    p = commands.add_parser("predict", help="the predicted video of a trajectory (MP4 and GIF)")
    p.add_argument("run", metavar="RUN_DIR")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--states", dest="states_csv", metavar="STATES.csv", help="a CSV with a column per joint (radians)"
    )
    source.add_argument("--data", metavar="DATA.h5", help="a store; with --trajectory, shown beside the truth")
    add_arguments(p, PredictSettings)
    p.add_argument("-o", "--output", required=True, metavar="OUT.mp4")


def _add_export_track(commands: argparse._SubParsersAction) -> None:
    from .commands.export import ExportSettings

    e = commands.add_parser(
        "export", help="run folders into one portable model file, with noise models calibrated on the val split"
    )
    e.add_argument(
        "--forward",
        dest="forward_run",
        metavar="RUN",
        action="append",
        help="a forward-model run (k-NN-FLOW, DECONV or GAN); repeated, one per camera of a store",
    )
    e.add_argument(
        "--inverse",
        dest="inverse_run",
        metavar="RUN",
        action="append",
        help="an inverse-model run; repeated, per camera",
    )
    e.add_argument(
        "--data",
        metavar="STORE.h5",
        help="the store to take references and calibration from (default: the one each run was trained on)",
    )
    add_arguments(e, ExportSettings)
    e.add_argument("-o", "--output", required=True, metavar="MODEL.pcm")

    t = commands.add_parser(
        "track", help="joint estimates with uncertainty for a video, image folder, ROS bag, store or live camera"
    )
    t.add_argument("model", metavar="MODEL", help="a model file (perceptcore export)")
    t.add_argument(
        "source",
        metavar="SOURCE",
        nargs="*",
        help="a video file, a folder of PNG/JPEG images, a ROS 1 or 2 bag, or a perceptcore store; several "
        "(or a pattern, @LIST, a folder of recordings): each into its own folder of OUT_DIR, with a summary",
    )
    add_arguments(t, TrackSettings)
    t.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="track several recordings a task each on a Dask cluster (its scheduler's address, or local)",
    )
    t.add_argument("--workers", type=int, metavar="N", help="with --cluster local: its processes (default: cores)")
    t.add_argument("-o", "--output", required=True, metavar="OUT_DIR")


def _run_export(args: argparse.Namespace) -> None:
    from .commands.export import ExportSettings, export_model

    settings = from_args(ExportSettings, args)
    model = export_model(
        args.output, settings, forward_run=args.forward_run, inverse_run=args.inverse_run, data=args.data
    )
    calibration = model.info["calibration"]
    print(f"wrote {args.output}: {model.describe()}")
    for name, view in model.views.items():
        camera = f"camera {name} " if model.others else ""
        c = view.info["calibration"]
        if "pixel_noise" in c:
            noise = c["pixel_noise"]
            print(
                f"  {camera}pixel noise: rank {noise['rank']}, scaled by {noise['alpha']:.1f} on held-out val frames; "
                f"image-only step from the truth {_deg(noise['truth_step_rms_deg'])} RMS"
            )
        if "inverse_val_rmse_deg" in c:
            print(f"  {camera}inverse model on val: RMSE {_deg(c['inverse_val_rmse_deg'])}")
    print(f"  process noise gamma {model.gamma:.3g}: {calibration['gamma_source']}")
    for method, scale in calibration.get("std_scale", {}).items():
        print(
            f"  {method} std scaled by {min(scale):.2f} to {max(scale):.2f} per joint, to be honest on the val trajectories"
        )
    if "std_scale" not in calibration and model.inverse is not None:
        print("  trackers' std as the filters state it: the val split has no trajectory to check it on")


def _run_track(args: argparse.Namespace) -> None:
    from .commands.track import track
    from .commands.track_batch import is_batch

    if is_batch(args.source):
        return _run_track_batch(args)
    if args.cluster is not None or args.workers is not None:
        raise ValueError("--cluster and --workers are for several recordings; give more than one SOURCE")
    source = args.source[0] if args.source else None
    summary = track(args.model, source, args.output, from_args(TrackSettings, args))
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


def _run_track_batch(args: argparse.Namespace) -> None:
    from .commands.track_batch import table, track_batch

    if args.workers is not None and args.cluster != "local":
        raise ValueError("--workers sizes a local cluster: give it with --cluster local")
    rows = track_batch(
        args.model, args.source, args.output, from_args(TrackSettings, args), cluster=args.cluster, workers=args.workers
    )
    print(table(rows), end="")
    failed = [r for r in rows if r["status"] == "failed"]
    print(f"tracked {len(rows) - len(failed)} of {len(rows)} recordings into {args.output}/ (summary.csv, summary.md)")
    if failed:
        raise ValueError(
            f"{len(failed)} of {len(rows)} recordings failed; the first, {failed[0]['recording']}: {failed[0]['error']}"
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
    from .experiments.occlusion import OcclusionSettings

    o = commands.add_parser("occlusion", help="occlusion detection from flow symmetry, scored against the simulator")
    o.add_argument("--forward", required=True, dest="forward_run", metavar="RUN", help="a k-NN-FLOW run")
    o.add_argument("--data", required=True, metavar="DATA.h5", help="a store with val, test and reference splits")
    add_arguments(o, OcclusionSettings)
    o.add_argument("-o", "--output", required=True, metavar="OUT_DIR")


def _add_view(commands: argparse._SubParsersAction) -> None:
    from .viewer import ViewSettings

    v = commands.add_parser("view", help="look at a model or a tracking run live in the browser")
    v.add_argument(
        "target",
        metavar="TARGET",
        help="a model file (perceptcore export), a forward-model run folder, or a track output folder",
    )
    add_arguments(v, ViewSettings)


def _run_view(args: argparse.Namespace) -> None:
    from .viewer import ViewSettings, view

    view(args.target, from_args(ViewSettings, args))


def _add_reproduce(commands: argparse._SubParsersAction) -> None:
    from .experiments.reproduce import ReproduceSettings

    r = commands.add_parser("reproduce", help="every experiment of the paper into DIR/report.md and report.html")
    add_arguments(r, ReproduceSettings)
    r.add_argument("-o", "--output", required=True, metavar="DIR")


def _run_reproduce(args: argparse.Namespace) -> None:
    from .experiments.reproduce import ReproduceSettings, reproduce

    done = reproduce(args.output, from_args(ReproduceSettings, args))
    ran = [name for name, d in done.items() if not d["cached"]]
    print(f"wrote {args.output}/report.md and report.html ({len(ran)} stages run, {len(done) - len(ran)} cached)")


def _add_demo(commands: argparse._SubParsersAction) -> None:
    from .experiments.demo import DemoSettings

    d = commands.add_parser("demo", help="the paper's Fig. 1 loop from nothing, in minutes: estimate, plan, predict")
    d.add_argument("-o", "--output", default="demo", metavar="DIR", help="where it writes (default ./demo)")
    add_arguments(d, DemoSettings)


def _run_demo(args: argparse.Namespace) -> None:
    from .experiments.demo import DemoSettings, run_demo

    started = time.monotonic()
    results = run_demo(args.output, from_args(DemoSettings, args))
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
    from .experiments.occlusion import OcclusionSettings, occlusion_experiment, results_markdown

    results = occlusion_experiment(args.forward_run, args.data, args.output, from_args(OcclusionSettings, args))
    print(results_markdown(results))
    print(f"wrote {args.output}/results.md, results.json, occlusion.png")


def _run_eval_tracking(args: argparse.Namespace) -> None:
    from .experiments.eval_tracking import TrackingSettings, results_markdown, track_experiment

    settings = from_args(TrackingSettings, args)
    results = track_experiment(args.inverse_run, args.forward_runs, args.data, args.output, settings)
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
        from .training.loop import EvalSettings

        table = evaluate_inverse(args.run, args.data, args.output, from_args(EvalSettings, args))
        print(inverse_table_markdown(table))
        print(f"wrote {args.output}/table.md, table.json")
        return
    from .commands.eval_forward import EvalForwardSettings, evaluate_forward, table_markdown

    table = evaluate_forward(args.runs, args.data, args.output, from_args(EvalForwardSettings, args))
    print(table_markdown(table))
    print(f"wrote {args.output}/table.md, table.json, grid.png")


def _run_predict(args: argparse.Namespace) -> None:
    from .commands.predict import PredictSettings, predict_video

    settings = from_args(PredictSettings, args)
    done = predict_video(args.run, args.output, settings, states_csv=args.states_csv, data=args.data)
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
    _name_flags(parser)
    return parser


def _name_flags(parser: argparse.ArgumentParser) -> None:
    """Gives each command's parsed arguments ``_flags``, each parameter's flag, so that a
    SettingError from the library reads as the flag the user typed."""
    flags = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _name_flags(sub)
        elif action.option_strings and action.dest != "help":
            flags[action.dest] = next(
                (o for o in action.option_strings if o.startswith("--")), action.option_strings[0]
            )
    parser.set_defaults(_flags=flags)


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
        text = err.with_flags(args._flags) if isinstance(err, SettingError) else err
        print(f"perceptcore: error: {text}", file=sys.stderr)
        return 1
    except Exception as err:  # the last resort: one line, not a traceback
        if debug:
            raise
        print(f"perceptcore: error: {type(err).__name__}: {err} (--debug shows the traceback)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
