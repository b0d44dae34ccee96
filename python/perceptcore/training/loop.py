"""What every training command shares: device choice, seeds, torchrun/DDP set-up, the time
budget, the epoch loop with its progress bar, checkpoints and optional TensorBoard (the splits'
frames: :mod:`perceptcore.training.frames`)."""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .._io import folder_lock, progress_bar
from ..models.checkpoint import CHECKPOINT, read_checkpoint, save_run
from ..models.config import Baseline, RunConfig, TrainOptions
from ..settings import OnBatchDevice, SettingError, check_device, setting
from .frames import Split


def check_environment(opts: TrainOptions) -> None:
    """Checks that the device the options name exists, and TensorBoard where it is asked for."""
    resolve_device(opts.device)
    if opts.tensorboard:
        TensorBoard.check_available()


@dataclass(frozen=True)
class EvalSettings(OnBatchDevice):
    """What an evaluation scores: one split of a store, on one device."""

    split: str = setting("test", "the split scored")


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU; ``cuda`` without CUDA is an error."""
    check_device(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SettingError(f"`device` {name}: this torch has no CUDA device (use `device` auto or cpu)")
    return device


def native_bf16() -> bool:
    """Whether this CPU has bfloat16 instructions (AMX-BF16 or AVX512-BF16); elsewhere bfloat16
    is emulated and far slower than float32 (docs/design.md). Read from /proc/cpuinfo; False
    where it cannot be read."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def cpu_name() -> str:
    """The processor's model name from /proc/cpuinfo, else what ``platform`` knows."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def autocast(opts: TrainOptions, device: torch.device):
    """The training forward pass's precision: with ``bf16``, convolutions and matmuls run in
    bfloat16 (weights, gradients and optimiser state stay float32). On CPUs with AMX-BF16 this
    more than doubles the small inverse CNN's samples/s (the small forward models gain little);
    elsewhere bfloat16 is emulated and far slower (:func:`native_bf16`)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.precision == "bf16")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class Distributed:
    """This process's place under torchrun (world 1 when run alone)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def shard(self, order: torch.Tensor) -> torch.Tensor:
        """This rank's share of an epoch's sample order (equal shares; the tail is dropped)."""
        per = len(order) // self.world
        return order[self.rank * per : (self.rank + 1) * per]

    def any(self, flag: bool) -> bool:
        """Whether any rank says so: ranks must agree on when to stop, or one waits forever."""
        if self.world == 1:
            return flag
        t = torch.tensor([int(flag)])
        dist.all_reduce(t)
        return bool(t)

    def check_agree(self, net: torch.nn.Module) -> None:
        """Raises RuntimeError unless every rank holds the same parameters, bit for bit, as
        data-parallel training keeps them (the same averaged gradients, the same steps): the
        elementwise minimum and maximum over the ranks must be equal. Buffers are left out: a
        rank's last forward pass updates its own (DDP broadcasts them at the next one)."""
        if self.world == 1:
            return
        tensors = [t.detach().reshape(-1).double().cpu() for t in net.parameters()]
        if not tensors:
            return
        low = torch.cat(tensors)
        high = low.clone()
        dist.all_reduce(low, op=dist.ReduceOp.MIN)
        dist.all_reduce(high, op=dist.ReduceOp.MAX)
        differ = int((low != high).sum())
        if differ:
            raise RuntimeError(
                f"the {self.world} processes' models differ in {differ} of {len(low)} values after training: "
                "the replicas have diverged"
            )

    def mean(self, value: float) -> float:
        if self.world == 1:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t) / self.world


@contextmanager
def distributed(device: torch.device):
    """Joins the torchrun process group (gloo on CPU, NCCL on CUDA) when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        yield Distributed(), device
        return
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        yield Distributed(dist.get_rank(), world, local), device
        # Ranks leave together: gloo aborts a process (std::terminate) whose peer has already
        # torn the group down, which made 2-process runs fail now and then at the very end.
        dist.barrier()
    finally:
        dist.destroy_process_group()


class Budget:
    """Stops training after ``epochs`` epochs or ``minutes`` minutes, whichever comes first."""

    def __init__(self, epochs: int | None, minutes: float | None) -> None:
        self.epochs = 10 if epochs is None and minutes is None else epochs
        self.minutes = minutes
        self.start = time.monotonic()

    def out_of_time(self) -> bool:
        return self.minutes is not None and time.monotonic() - self.start > 60 * self.minutes

    def more_epochs(self, done: int) -> bool:
        return (self.epochs is None or done < self.epochs) and not self.out_of_time()

    def progress(self, epochs_done: float) -> float:
        """How much of the budget is spent, in [0, 1]: the larger of the time and epoch shares."""
        shares = [0.0]
        if self.minutes is not None:
            shares.append((time.monotonic() - self.start) / (60 * self.minutes))
        if self.epochs is not None:
            shares.append(epochs_done / self.epochs)
        return min(max(shares), 1.0)


STALL_STEPS = 500  # optimiser steps after which a model still at its constant-output loss is stopped
STALL_RATIO = 0.98


class TrainingStalled(ValueError):
    """The validation loss stayed at the level of a constant output: the model is not learning."""


def cosine_lr(base: float, progress: float) -> float:
    """Cosine decay from ``base`` to base / 100 over the budget."""
    return base * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress)))


class TensorBoard:
    """Scalars to RUN_DIR/tensorboard when asked for (needs the ``tensorboard`` package)."""

    def __init__(self, run_dir, enabled: bool) -> None:
        self.writer = None
        if enabled:
            self.check_available()
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    @staticmethod
    def check_available() -> None:
        try:
            import torch.utils.tensorboard  # noqa: F401
        except ImportError:
            raise SettingError("`tensorboard` needs the tensorboard package: pip install tensorboard") from None

    def scalar(self, name: str, value: float, step: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def run_lock(run: Path, ranks: Distributed):
    """The run folder's lock (:func:`perceptcore._io.folder_lock`), held by the process that
    writes the run (rank 0 under torchrun): a second command that would write it fails at once."""
    return folder_lock(run) if ranks.main else nullcontext()


def prepare_run(run: Path, config: RunConfig, net: torch.nn.Module, optimizers: dict, resume: bool) -> RunConfig:
    """The config to train on: the fresh one, or (``resume``) the stored run's, after checking
    that it is the same model on the same data and loading its weights and optimiser states.
    Records each optimiser's starting learning rate for the schedule (a resumed state brings its own)."""
    for opt in optimizers.values():
        for group in opt.param_groups:
            group["initial_lr"] = group["lr"]
    for stale in run.glob(".*.tmp*"):  # a killed writer's temporaries (the caller holds the run's lock)
        stale.unlink()
    if resume and (run / CHECKPOINT).is_file():
        checkpoint = read_checkpoint(run)
        stored = checkpoint["config"]
        for key in ("model", "data", "camera"):
            if getattr(stored, key) != getattr(config, key):
                raise SettingError(
                    f"`resume`: the run in {str(run)!r} has a different {key} ({getattr(stored, key)!r})"
                )
        net.load_state_dict(checkpoint["weights"])
        for name, opt in optimizers.items():
            opt.load_state_dict(checkpoint["optimizers"][name])
        stored.train = config.train
        return stored
    if resume:
        old = " (a run written by an older perceptcore, without one)" if (run / "config.json").is_file() else ""
        raise FileNotFoundError(f"--resume: {str(run)!r} has no {CHECKPOINT} to resume{old}")
    if (run / "config.json").is_file() or (run / CHECKPOINT).is_file():
        raise FileExistsError(f"{str(run)!r} already holds a run; pass --resume to continue it or pick a new folder")
    return config


def begin_training(
    run_dir: str | os.PathLike, data: str | os.PathLike, options: TrainOptions | None
) -> tuple[TrainOptions, Path, str, Budget, torch.device]:
    """What a trainer starts from: its options (the defaults where None), checked against this
    machine; the run folder; the store's absolute path; the budget; the device."""
    opts = options or TrainOptions()
    check_environment(opts)
    return (
        opts,
        Path(run_dir),
        str(Path(data).resolve()),
        Budget(opts.epochs, opts.minutes),
        resolve_device(opts.device),
    )


def new_run_config(kind: str, section, data: str, splits: str, train: Split, opts: TrainOptions, **extra) -> RunConfig:
    """The config of a new run of ``section`` trained on the ``splits`` (held in ``train``) of
    the store ``data`` with ``opts``."""
    return RunConfig(
        kind=kind,
        name=section.name,
        model=section,
        data=data,
        joint_names=train.dataset.joint_names,
        train=opts,
        train_splits=splits,
        **extra,
    )


def fit(
    run: Path,
    net: torch.nn.Module,
    optimizers: dict[str, torch.optim.Optimizer],
    config: RunConfig,
    opts: TrainOptions,
    budget: Budget,
    ranks: Distributed,
    n_train: int,
    step: Callable[[torch.Tensor], float],
    validate: Callable[[], dict],
    baseline: Baseline | None = None,
    prefetch: Callable[[torch.Tensor], None] | None = None,
) -> RunConfig:
    """The epoch loop: shuffled (and, under torchrun, sharded) batches of row indices into
    ``step`` (which returns the batch loss), the learning-rate schedule, a progress bar with loss
    and samples/s, ``validate`` (a dict with at least ``val_loss``) after each epoch, the history
    in ``config`` and a checkpoint after each epoch. With a ``baseline``, an epoch that ends at
    its level after ``STALL_STEPS`` steps raises :class:`TrainingStalled` (the epochs saved
    before stay). ``prefetch(rows)`` is told each next batch's rows before a step, so that a
    streamed split reads them meanwhile. Returns the final config."""
    if baseline is not None:
        config.baseline = baseline
    board = TensorBoard(run, opts.tensorboard and ranks.main)
    started = time.monotonic() - config.seconds
    try:
        first_epoch = config.epoch  # --epochs counts the epochs of this call, also on --resume
        while not ranks.any(not budget.more_epochs(config.epoch - first_epoch)):
            epoch = config.epoch
            order = ranks.shard(torch.randperm(n_train, generator=torch.Generator().manual_seed(opts.seed + epoch)))
            batches = order.split(opts.batch_size)
            bar = progress_bar(
                batches, desc=f"{config.name} epoch {epoch + 1}", unit="batch", enabled=opts.progress and ranks.main
            )
            t0 = time.monotonic()
            total, seen = _epoch_steps(
                bar, batches, optimizers, config, opts, budget, ranks, step, board, epoch - first_epoch, prefetch
            )
            bar.close()
            net.eval()
            with torch.no_grad():
                metrics = validate()
            net.train()
            train_loss = ranks.mean(total / max(seen, 1))
            config.epoch = epoch + 1
            config.history.append(
                {
                    "epoch": epoch + 1,
                    "train_loss": train_loss,
                    **metrics,
                    "samples_per_s": seen * ranks.world / max(time.monotonic() - t0, 1e-9),
                }
            )
            board.scalar("val/loss", metrics["val_loss"], config.step)
            _check_learning(config, metrics["val_loss"], baseline, opts.lr)
            config.seconds = time.monotonic() - started
            ranks.check_agree(net)
            if ranks.main:
                tqdm.write(f"{config.name} epoch {epoch + 1}: train {train_loss:.5f}  val {metrics['val_loss']:.5f}")
                save_run(run, net, config, optimizers)
        config.seconds = time.monotonic() - started
        if ranks.main:
            save_run(run, net, config, optimizers)
    finally:
        board.close()
    return config


def _epoch_steps(
    bar, batches, optimizers, config: RunConfig, opts: TrainOptions, budget, ranks, step, board, done: int, prefetch
):
    """One epoch's optimiser steps (``done`` epochs of this call before it), the learning rate
    following the schedule; (the summed batch loss, the samples seen) on this rank."""
    total, seen, t0 = 0.0, 0, time.monotonic()
    if prefetch is not None and batches:
        prefetch(batches[0])
    for i, rows in enumerate(bar):
        if opts.lr_schedule == "cosine":
            # Ranks average their progress so that they keep identical weights.
            progress = ranks.mean(budget.progress(done + i / len(batches)))
            for opt in optimizers.values():
                for group in opt.param_groups:
                    group["lr"] = cosine_lr(group["initial_lr"], progress)
        if prefetch is not None and i + 1 < len(batches):
            prefetch(batches[i + 1])
        loss = step(rows)
        total += loss * len(rows)
        seen += len(rows)
        config.step += 1
        rate = seen * ranks.world / max(time.monotonic() - t0, 1e-9)
        bar.set_postfix(loss=f"{loss:.5f}", samples_s=f"{rate:.0f}")
        board.scalar("train/loss", loss, config.step)
        if ranks.any(budget.out_of_time()):
            break
    return total, seen


def _check_learning(config: RunConfig, val_loss: float, baseline: Baseline | None, lr: float) -> None:
    """TrainingStalled where, after ``STALL_STEPS`` steps, the validation loss is still the baseline's."""
    if baseline is not None and config.step >= STALL_STEPS and val_loss >= STALL_RATIO * baseline.val_loss:
        raise TrainingStalled(
            f"{config.name} is not learning: after {config.step} steps its validation loss "
            f"{val_loss:.5f} is still that of {baseline.what} ({baseline.val_loss:.5f}); "
            f"try a lower --lr (now {lr:g})"
        )
