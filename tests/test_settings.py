"""Typed settings: the command line is derived from them, and JSON goes back through them with
every value checked."""

import json

import pytest

from perceptcore.cli import build_parser, main
from perceptcore.commands.align import AlignSettings
from perceptcore.commands.eval_forward import EvalForwardSettings
from perceptcore.commands.export import ExportSettings
from perceptcore.commands.predict import PredictSettings
from perceptcore.commands.track import TrackSettings
from perceptcore.data.lerobot import LeRobotSettings
from perceptcore.data.preview import PreviewSettings
from perceptcore.data.rosbag import RosbagSettings
from perceptcore.data.sim import GenerateSettings
from perceptcore.data.video import VideoSettings
from perceptcore.experiments.demo import DemoSettings
from perceptcore.experiments.eval_tracking import TrackingSettings
from perceptcore.experiments.occlusion import OcclusionSettings
from perceptcore.experiments.reproduce import ReproduceSettings
from perceptcore.models import RunConfig, TrainOptions
from perceptcore.settings import SettingError, from_args, from_dict, to_dict
from perceptcore.training.forward import ForwardSettings
from perceptcore.training.inverse import InverseSettings
from perceptcore.training.loop import EvalSettings
from perceptcore.viewer import ViewSettings

TOPICS = ["--image-topic", "/c", "--joint-topic", "/j", "--joints", "a"]
COMMANDS = [
    (["data", "generate", "-o", "x.h5"], [GenerateSettings]),
    (["data", "import-rosbag", "b.bag", *TOPICS, "-o", "x.h5"], [RosbagSettings]),
    (["data", "import-video", "v.mp4", "--csv", "j.csv", "--joints", "a", "-o", "x.h5"], [VideoSettings]),
    (["data", "import-lerobot", "dir", "--camera", "top", "-o", "x.h5"], [LeRobotSettings]),
    (["data", "preview", "x.h5", "-o", "p.png"], [PreviewSettings]),
    (["train", "forward", "--model", "deconv", "--data", "d.h5", "-o", "r"], [TrainOptions]),
    (["train", "inverse", "--data", "d.h5", "-o", "r"], [InverseSettings, TrainOptions]),
    (["eval", "forward", "r", "--data", "d.h5", "-o", "o"], [EvalForwardSettings]),
    (["eval", "inverse", "r", "--data", "d.h5", "-o", "o"], [EvalSettings]),
    (["eval", "tracking", "--inverse", "i", "--forward", "f", "--data", "d.h5", "-o", "o"], [TrackingSettings]),
    (["predict", "r", "--states", "s.csv", "-o", "v.mp4"], [PredictSettings]),
    (["export", "--forward", "r", "-o", "m.pcm"], [ExportSettings]),
    (["track", "model.pcm", "video.mp4", "-o", "out"], [TrackSettings]),
    (["align", "m.pcm", "--data", "d.h5"], [AlignSettings]),
    (["occlusion", "--forward", "r", "--data", "d.h5", "-o", "o"], [OcclusionSettings]),
    (["view", "m.pcm"], [ViewSettings]),
    (["demo"], [DemoSettings]),
    (["reproduce", "-o", "o"], [ReproduceSettings]),
]
REQUIRED = {  # what the defaults cannot give
    RosbagSettings: dict(image_topic="/c", joint_topic="/j", joints=["a"]),
    VideoSettings: dict(joints=["a"]),
    LeRobotSettings: dict(camera="top"),
    AlignSettings: dict(data="d.h5"),
}


@pytest.mark.parametrize(("argv", "classes"), COMMANDS, ids=[" ".join(c[0][:2]) for c in COMMANDS])
def test_command_line_defaults_are_the_dataclass_defaults(argv, classes):
    args = build_parser().parse_args(argv)
    for cls in classes:
        assert from_args(cls, args) == cls(**REQUIRED.get(cls, {}))


def test_a_repeated_flag_gives_a_list_of_its_items():
    argv = ["eval", "tracking", "--inverse", "i", "--forward", "f", "--data", "d.h5", "-o", "o"]
    args = build_parser().parse_args([*argv, "--trajectory", "9", "--trajectory", "3"])
    assert from_args(TrackingSettings, args).trajectories == [9, 3]
    assert args.forward_runs == ["f"]


def test_a_setting_error_names_the_parameter_and_the_command_line_its_flag(tmp_path, capsys):
    with pytest.raises(SettingError, match=r"^image_size must be in \[8, 1024\], got 4$"):
        GenerateSettings(image_size=4)
    with pytest.raises(SettingError, match=r"^step must be in \(0, max_lag\], got 2.0$"):
        AlignSettings(data="d.h5", step=2.0)
    assert main(["data", "generate", "--size", "4", "-o", str(tmp_path / "x.h5")]) == 1
    assert capsys.readouterr().err == "perceptcore: error: --size must be in [8, 1024], got 4\n"
    assert main(["align", "m.pcm", "--data", "d.h5", "--step", "2"]) == 1
    assert capsys.readouterr().err == "perceptcore: error: --step must be in (0, --max-lag], got 2.0\n"


def test_flags_set_fields_and_help_shows_the_defaults(capsys):
    args = build_parser().parse_args(
        ["train", "forward", "--model", "knnflow", "--k", "2", "--fc", "8,16", "--no-paint", "--minutes", "0.5"]
        + ["--data", "d.h5", "-o", "r"]
    )
    assert from_args(ForwardSettings, args) == ForwardSettings("knnflow", 2, fc=(8, 16), paint=False)
    assert from_args(TrainOptions, args) == TrainOptions(minutes=0.5)
    with pytest.raises(SystemExit):
        main(["data", "generate", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "frames, for uniform (default 1000)" in help_text
    assert "image side in pixels (the paper's: 256) (default 64)" in help_text


def test_epochs_and_minutes_exclude_each_other(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "inverse", "--data", "d", "--epochs", "2", "--minutes", "1", "-o", "r"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_json_round_trip_keeps_every_type():
    settings = GenerateSettings(
        scene="urdf",
        urdf="robot.urdf",
        joints=["a", "b"],
        joint_ranges={"a": (-1.0, 1.0)},
        camera_eye=(1.0, 0.0, 1.0),
        camera_target=(0.0, 0.0, 0.0),
    )
    back = from_dict(GenerateSettings, json.loads(json.dumps(to_dict(settings))), "source")
    assert back == settings and isinstance(back.camera_eye, tuple) and back.joint_ranges["a"] == (-1.0, 1.0)
    forward = ForwardSettings("gan", preset="small").resolve(4, 32)
    assert from_dict(type(forward), to_dict(forward), "model") == forward


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"lr": "fast"}, r"config.json: train.lr must be float, got \"fast\""),
        ({"batch_size": 2.5}, r"train.batch_size must be int, got 2.5"),
        ({"epochs": True}, r"train.epochs must be int, got true"),
        ({"momentum": 0.9}, r"config.json: train has unknown setting momentum"),
        ({"lr_schedule": "step"}, r"config.json: train: lr_schedule must be cosine or constant, got 'step'"),
    ],
)
def test_a_run_config_with_a_bad_value_names_it(change, message):
    forward = ForwardSettings("deconv").resolve(2, 16)
    config = to_dict(RunConfig("forward", forward.name, forward, "d.h5", ["a", "b"]))
    assert RunConfig.from_dict(config, "config.json") == RunConfig("forward", forward.name, forward, "d.h5", ["a", "b"])
    config["train"].update(change)
    with pytest.raises(ValueError, match=message):
        RunConfig.from_dict(config, "config.json")


def test_a_run_config_of_the_wrong_shape_is_refused():
    forward = to_dict(ForwardSettings("deconv").resolve(2, 16))
    with pytest.raises(ValueError, match="3 joint names for a 2-joint model"):
        RunConfig.from_dict(
            {"kind": "forward", "name": "x", "model": forward, "data": "d", "joint_names": list("abc")}, "c"
        )
    with pytest.raises(ValueError, match=r"c: model.trunk.fc\[1\] must be int"):
        bad = {**forward, "trunk": {**forward["trunk"], "fc": [8, "wide"]}}
        RunConfig.from_dict({"kind": "forward", "name": "x", "model": bad, "data": "d", "joint_names": ["a", "b"]}, "c")
    with pytest.raises(ValueError, match="c lacks data"):
        RunConfig.from_dict({"kind": "forward", "name": "x", "model": forward, "joint_names": ["a", "b"]}, "c")
    with pytest.raises(ValueError, match="not a forward or inverse run"):
        RunConfig.from_dict({"kind": "gan"}, "c")
