"""What every training command shares: device choice, seeds, torchrun/DDP set-up, the time
budget, the progress bar, optional TensorBoard."""

from __future__ import annotations

import math
import os
import random
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU; ``cuda`` without CUDA is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: this torch has no CUDA device (use --device auto or cpu)")
    return device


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
    finally:
        dist.destroy_process_group()


class Budget:
    """Stops training after ``epochs`` epochs or ``minutes`` minutes, whichever comes first."""

    def __init__(self, epochs: int | None, minutes: float | None) -> None:
        if epochs is None and minutes is None:
            epochs = 10
        if epochs is not None and epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {epochs}")
        if minutes is not None and not minutes > 0:
            raise ValueError(f"--minutes must be > 0, got {minutes}")
        self.epochs, self.minutes = epochs, minutes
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


def cosine_lr(base: float, progress: float) -> float:
    """Cosine decay from ``base`` to base / 100 over the budget."""
    return base * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress)))


class TensorBoard:
    """Scalars to RUN_DIR/tensorboard when asked for (needs the ``tensorboard`` package)."""

    def __init__(self, run_dir, enabled: bool) -> None:
        self.writer = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ValueError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
            self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def scalar(self, name: str, value: float, step: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
