"""The typed records of a run folder's ``config.json`` (:class:`RunConfig`): what the model is
(:class:`ForwardModelConfig` or :class:`InverseModelConfig`, what :func:`build_forward` and
:func:`build_inverse` take and a model file stores), how it was trained (:class:`TrainOptions`,
from which ``perceptcore train``'s options are derived) and how far it got. Each is read back
with :func:`perceptcore.settings.from_dict`, which checks every value's type, and validates
itself in ``__post_init__``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..settings import (
    BATCH_DEVICE,
    ImageSize,
    SettingError,
    as_image_size,
    check_at_least,
    check_device,
    check_positive,
    device_setting,
    from_dict,
    memory_bytes,
    seed_setting,
    setting,
    size_text,
    to_dict,
)
from .inverse import InverseConfig
from .presets import TrunkConfig

FORWARD_MODELS = ("knnflow", "deconv", "gan", "nn")
PRECISIONS = ("fp32", "bf16")
LR_SCHEDULES = ("cosine", "constant")


@dataclass(frozen=True)
class ForwardModelConfig:
    """A forward model: ``model`` (knnflow, deconv, gan, nn) for ``dof`` joints and images of
    ``image_size`` (height, width; an int is a square, as older files hold it); ``trunk`` is the network (none for 1-NN); k-NN models take their
    ``k`` references from ``reference_split`` of the run's store; k-NN-FLOW's raw flow is scaled by
    ``flow_scale`` pixels and ``paint`` blends in a painted image; the GAN's generator weighs its
    pixel L2 term by ``l2`` and draws ``latent`` noise inputs, its condition jittered by
    ``condition_noise``."""

    model: str
    dof: int
    image_size: int | ImageSize
    k: int = 1
    preset: str = "small"
    reference_split: str = "reference"
    trunk: TrunkConfig | None = None
    flow_scale: float | None = None
    paint: bool = False
    l2: float = 0.0
    latent: int = 8
    condition_noise: float = 0.05

    def __post_init__(self) -> None:
        if self.model not in FORWARD_MODELS:
            raise ValueError(f"unknown forward model {self.model!r}; choose one of {', '.join(FORWARD_MODELS)}")
        object.__setattr__(self, "image_size", as_image_size(self.image_size))
        if self.dof < 1:
            raise ValueError(f"a forward model needs dof >= 1, got {self.dof}")
        if self.k < 1:
            raise SettingError(f"`k` must be >= 1, got {self.k}")
        if self.model != "nn" and self.trunk is None:
            raise ValueError(f"a {self.model} model needs a trunk")
        if self.trunk is not None and self.trunk.image_size != self.image_size:
            raise ValueError(f"the trunk is {size_text(self.trunk.image_size)}, the model {size_text(self.image_size)}")
        if self.flow_scale is not None and not (math.isfinite(self.flow_scale) and self.flow_scale > 0):
            raise SettingError(f"`flow_scale` must be a finite number > 0, got {self.flow_scale}")
        if not (math.isfinite(self.l2) and self.l2 >= 0):
            raise SettingError(f"`gan_l2` must be a finite number >= 0, got {self.l2}")

    @property
    def name(self) -> str:
        """The paper's name: 2-NN-FLOW (2-NN-FLOW+paint when it paints), DECONV, GAN, 1-NN."""
        if self.model == "knnflow":
            return f"{self.k}-NN-FLOW" + ("+paint" if self.paint else "")
        return {"deconv": "DECONV", "gan": "GAN", "nn": "1-NN"}[self.model]


@dataclass(frozen=True)
class InverseModelConfig:
    """An inverse CNN for ``dof`` joints from the named ``preset`` with ``cnn``'s layers."""

    dof: int
    image_size: int | ImageSize
    cnn: InverseConfig
    preset: str = "small"
    model: str = "inverse"

    def __post_init__(self) -> None:
        if self.model != "inverse":
            raise ValueError(f"an inverse model section has model 'inverse', got {self.model!r}")
        object.__setattr__(self, "image_size", as_image_size(self.image_size))
        if self.dof < 1 or self.cnn.image_size != self.image_size:
            raise ValueError(f"an inverse model needs dof >= 1 and a {size_text(self.image_size)} CNN")

    @property
    def name(self) -> str:
        return "INVERSE"


@dataclass
class TrainOptions:
    """How a model trains: the budget (``epochs`` or ``minutes``, whichever ends first; 10 epochs
    when neither is given), the optimiser (AdamW) and its schedule, precision, seed and device."""

    epochs: int | None = setting(None, "epochs to train (default 10 unless --minutes is given)", exclusive="budget")
    minutes: float | None = setting(None, "a time budget instead of --epochs", exclusive="budget")
    batch_size: int = setting(32, "samples per optimiser step")
    lr: float = setting(1e-3, "learning rate")
    lr_schedule: str = setting(
        "cosine", "cosine: decay to lr / 100 over the --epochs or --minutes budget", choices=LR_SCHEDULES
    )
    weight_decay: float = setting(1e-4, "decoupled weight decay (AdamW)")
    precision: str = setting(
        "fp32",
        "bf16: mixed precision (bfloat16 convolutions and matmuls, float32 weights); twice the small "
        "inverse CNN's samples/s on CPUs with AMX-BF16, slower on CPUs without them",
        choices=PRECISIONS,
    )
    seed: int = seed_setting("the weights and the sample order")
    device: str = device_setting(BATCH_DEVICE)
    tensorboard: bool = setting(False, "log to RUN_DIR/tensorboard")
    frame_memory: str = setting(
        "auto",
        "memory the training frames may take; a larger split is read from the store batch by batch "
        "(auto: half the memory available; or a size such as 2G)",
        metavar="SIZE",
    )
    max_val: int = setting(512, "validation frames used each epoch", cli=False)
    progress: bool = setting(True, "progress bars", cli=False)

    def __post_init__(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise SettingError(f"`lr_schedule` must be cosine or constant, got {self.lr_schedule!r}")
        if self.precision not in PRECISIONS:
            raise SettingError(f"`precision` must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        check_at_least(self, 1, "batch_size", "max_val")
        if self.epochs is not None:
            check_at_least(self, 1, "epochs")
        check_positive(self, "lr", "minutes")
        check_positive(self, "weight_decay", inclusive=True)
        check_device(self.device)
        memory_bytes(self.frame_memory)


@dataclass(frozen=True)
class Baseline:
    """The validation loss of a constant output (``what``: e.g. the mean training image); a model
    that does not get below it is not learning (:func:`perceptcore.training.loop.fit`)."""

    val_loss: float
    what: str


@dataclass
class RunConfig:
    """A run folder's ``config.json``: the model (``kind`` forward or inverse, its paper ``name``),
    the store it learnt from (``data``, its ``camera``; ``train_splits`` and ``augment`` for an inverse model), its joints, how it
    was trained, how far it got (``epoch``, optimiser ``step``, ``seconds``) and each epoch's
    figures (``history``: train_loss, val_loss, samples_per_s and the model's own)."""

    kind: str
    name: str
    model: ForwardModelConfig | InverseModelConfig
    data: str
    joint_names: list[str]
    train: TrainOptions = field(default_factory=TrainOptions)
    epoch: int = 0
    step: int = 0
    seconds: float = 0.0
    history: list[dict] = field(default_factory=list)
    train_splits: str | None = None
    augment: str | None = None
    baseline: Baseline | None = None
    camera: str | None = None  # the store's camera it learnt (None: the first, as runs made before several cameras)

    def __post_init__(self) -> None:
        if self.kind not in ("forward", "inverse"):
            raise ValueError(f"kind must be forward or inverse, got {self.kind!r}")
        if isinstance(self.model, InverseModelConfig) != (self.kind == "inverse"):
            raise ValueError(f"a {self.kind} run with a {type(self.model).__name__}")
        if len(self.joint_names) != self.model.dof:
            raise ValueError(f"{len(self.joint_names)} joint names for a {self.model.dof}-joint model")

    def to_dict(self) -> dict:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict, where: str) -> RunConfig:
        """Reads ``config.json``'s contents; the ``kind`` picks the model section's type."""
        if not isinstance(data, dict) or data.get("kind") not in ("forward", "inverse"):
            kind = data.get("kind") if isinstance(data, dict) else None
            raise ValueError(f"{where} is not a forward or inverse run (kind {kind!r})")
        section = ForwardModelConfig if data["kind"] == "forward" else InverseModelConfig
        model = from_dict(section, data.get("model"), f"{where}: model")
        return from_dict(RunConfig, {**data, "model": to_dict(model)}, where)
