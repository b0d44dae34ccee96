"""Training forward models (``perceptcore train forward``).

L2 loss on pixels plus weight decay, Adam (AdamW: decoupled weight decay; the paper's coupled
L2 term, Adam's ``weight_decay``, at 1e-5 kept the flow from learning at all here). A k-NN-FLOW training sample draws its k references
at random from its 10 nearest reference states (distinct trajectories, never its own
trajectory), as the paper does against over-fitting; validation uses the k nearest. The GAN
trains adversarially (its validation loss is still the pixel L2, for comparison). The 1-NN
baseline has nothing to learn: it is evaluated and saved.

The splits are read into memory as uint8 (a 64 px split of 20k frames is 245 MB).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from ..data import open as open_dataset
from ..models.checkpoint import CONV_LAYOUT, FORWARD_MODELS, build_forward, load_weights, model_name, read_config, save_run
from ..models.forward import CGAN, KNNFlow, NearestNeighbor, ReferenceSet
from ..models.presets import TrunkConfig, trunk_preset
from .training import Budget, TensorBoard, cosine_lr, distributed, resolve_device, seed_everything

CANDIDATES = 10  # references a training sample draws from


@dataclasses.dataclass
class TrainOptions:
    epochs: int | None = None
    minutes: float | None = None
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lr_schedule: str = "cosine"  # or "constant"
    seed: int = 0
    device: str = "auto"
    max_val: int = 512  # validation frames used each epoch
    tensorboard: bool = False
    progress: bool = True


class Split:
    """One split in memory: states [N, n], images uint8 [N, H, W, 3], trajectory [N]."""

    def __init__(self, path, name: str, limit: int | None = None) -> None:
        ds = open_dataset(path, split=name)
        if len(ds) == 0:
            raise ValueError(f"split {name!r} of {str(path)!r} is empty")
        items = torch.arange(len(ds))
        if limit is not None and len(ds) > limit:
            items = torch.linspace(0, len(ds) - 1, limit).round().long()
        self.dataset = ds
        self.states = ds.states[items].float()
        self.trajectory = ds.trajectory[items]
        self.images = ds.images(items)

    def __len__(self) -> int:
        return len(self.states)

    def targets(self, rows: torch.Tensor, device: torch.device) -> torch.Tensor:
        return self.images[rows].to(device).permute(0, 3, 1, 2).float().div_(255)


def model_section(model: str, k: int, preset: str, dof: int, image_size: int, reference_split: str,
                  flow_scale: float | None, widths: dict | None = None) -> dict:  # fmt: skip
    """The run config's ``model`` section; ``widths`` (fc, bottleneck, channels) override the preset's."""
    section = {"model": model, "k": k if model == "knnflow" else 1, "dof": dof, "image_size": image_size,
               "preset": preset, "reference_split": reference_split}  # fmt: skip
    if model != "nn":
        trunk = trunk_preset(preset, image_size).to_dict()
        unknown = set(widths or {}) - {"fc", "bottleneck", "channels"}
        if unknown:
            raise ValueError(f"unknown width {', '.join(sorted(unknown))}; widths are fc, bottleneck and channels")
        trunk.update({key: value for key, value in (widths or {}).items() if value is not None})
        section["trunk"] = TrunkConfig.from_dict(trunk).to_dict()
    if model == "knnflow":
        section["flow_scale"] = flow_scale if flow_scale is not None else image_size / 8
    return section


def _candidates(refs: ReferenceSet, split: Split, k: int) -> torch.Tensor:
    """[N, 10] reference indices per sample (-1 where fewer trajectories are eligible)."""
    indices, _ = refs.index.query(split.states, CANDIDATES, exclude=split.trajectory)
    eligible = (indices >= 0).sum(1)
    if int(eligible.min()) < k:
        raise ValueError(f"some training frames have fewer than k = {k} reference trajectories other than their own")
    return indices


def _draw(candidates: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """k distinct picks per row among each row's eligible candidates."""
    keys = torch.rand(candidates.shape, generator=generator)
    keys[candidates < 0] = 2.0  # never picked
    picks = keys.argsort(dim=1)[:, :k]
    return candidates.gather(1, picks)


def train_forward(run_dir: str | os.PathLike, *, data: str | os.PathLike, model: str, k: int = 1,
                  preset: str = "small", flow_scale: float | None = None, widths: dict | None = None,
                  options: TrainOptions | None = None,
                  resume: bool = False) -> dict:  # fmt: skip
    """Trains (or resumes) a forward model into ``run_dir``; returns the run config."""
    opts = options or TrainOptions()
    if model not in FORWARD_MODELS:
        raise ValueError(f"unknown forward model {model!r}; choose one of {', '.join(FORWARD_MODELS)}")
    if k < 1 or k > CANDIDATES:
        raise ValueError(f"--k must be in [1, {CANDIDATES}], got {k}")
    if opts.lr_schedule not in ("cosine", "constant"):
        raise ValueError(f"--lr-schedule must be cosine or constant, got {opts.lr_schedule!r}")
    if opts.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {opts.batch_size}")
    run = Path(run_dir)
    data = str(Path(data).resolve())
    budget = Budget(opts.epochs, opts.minutes)
    device = resolve_device(opts.device)
    with distributed(device) as (dd, device):
        seed_everything(opts.seed)
        train = Split(data, "train")
        val = Split(data, "val", opts.max_val)
        refs = ReferenceSet.from_dataset(open_dataset(data, split="reference"))
        dof, image_size = train.states.shape[1], train.images.shape[1]
        section = model_section(model, k, preset, dof, image_size, "reference", flow_scale, widths)
        config = {"kind": "forward", "name": model_name(section), "model": section, "data": data,
                  "joint_names": train.dataset.joint_names, "train": dataclasses.asdict(opts),
                  "epoch": 0, "step": 0, "history": [], "seconds": 0.0}  # fmt: skip
        net = build_forward(section)
        if isinstance(net, KNNFlow | NearestNeighbor):
            net.set_references(refs)
        else:
            net.normalizer.fit(refs.states)
        net.to(device, memory_format=CONV_LAYOUT)
        optimizers = _optimizers(net, opts)
        for opt in optimizers.values():
            for group in opt.param_groups:
                group["initial_lr"] = group["lr"]
        if resume and (run / "config.json").is_file():
            config = _resume(run, config, net, optimizers)
        elif resume:
            raise FileNotFoundError(f"--resume: {str(run)!r} has no run to resume")
        elif (run / "config.json").is_file():
            raise FileExistsError(f"{str(run)!r} already holds a run; pass --resume to continue it or pick a new folder")
        ddp = {name: DistributedDataParallel(m) for name, m in _trainable(net).items()} if dd.world > 1 else {}
        candidates = _candidates(refs, train, net.k) if isinstance(net, KNNFlow) else None
        board = TensorBoard(run, opts.tensorboard and dd.main)
        generator = torch.Generator().manual_seed(opts.seed * 1000 + dd.rank)
        started = time.monotonic() - config["seconds"]
        try:
            if model == "nn":
                config["history"].append({"epoch": 0, "val_loss": _validate(net, val, device)})
            first_epoch = config["epoch"]  # --epochs counts the epochs of this call, also on --resume
            while model != "nn" and not dd.any(not budget.more_epochs(config["epoch"] - first_epoch)):
                epoch = config["epoch"]
                order = dd.shard(torch.randperm(len(train), generator=torch.Generator().manual_seed(opts.seed + epoch)))
                batches = order.split(opts.batch_size)
                bar = tqdm(batches, desc=f"{config['name']} epoch {epoch + 1}", unit="batch",
                           disable=not (opts.progress and dd.main))  # fmt: skip
                total, seen, t0 = 0.0, 0, time.monotonic()
                for i, rows in enumerate(bar):
                    if opts.lr_schedule == "cosine":
                        # Ranks average their progress so that they keep identical weights.
                        progress = dd.mean(budget.progress(epoch - first_epoch + i / len(batches)))
                        for opt in optimizers.values():
                            for group in opt.param_groups:
                                group["lr"] = cosine_lr(group["initial_lr"], progress)
                    loss = _step(net, ddp, optimizers, train, rows, refs, candidates, generator, device)
                    total += loss * len(rows)
                    seen += len(rows)
                    config["step"] += 1
                    rate = seen * dd.world / max(time.monotonic() - t0, 1e-9)
                    bar.set_postfix(loss=f"{loss:.5f}", samples_s=f"{rate:.0f}")
                    board.scalar("train/loss", loss, config["step"])
                    if dd.any(budget.out_of_time()):
                        break
                bar.close()
                val_loss = _validate(net, val, device)
                train_loss = dd.mean(total / max(seen, 1))
                config["epoch"] = epoch + 1
                config["history"].append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val_loss,
                                          "samples_per_s": seen * dd.world / max(time.monotonic() - t0, 1e-9)})  # fmt: skip
                board.scalar("val/loss", val_loss, config["step"])
                config["seconds"] = time.monotonic() - started
                if dd.main:
                    tqdm.write(f"{config['name']} epoch {epoch + 1}: train {train_loss:.5f}  val {val_loss:.5f}",
                               file=None)  # fmt: skip
                    save_run(run, net, config, optimizers)
            config["seconds"] = time.monotonic() - started
            if dd.main:
                save_run(run, net, config, optimizers)
        finally:
            board.close()
    return config


def _trainable(net) -> dict[str, torch.nn.Module]:
    if isinstance(net, CGAN):
        return {"generator": net.generator, "discriminator": net.discriminator}
    if isinstance(net, NearestNeighbor):
        return {}
    return {"model": net}


def _optimizers(net, opts: TrainOptions) -> dict[str, torch.optim.Optimizer]:
    # The GAN gets DCGAN's settings.
    lr, betas = (2e-4, (0.5, 0.999)) if isinstance(net, CGAN) else (opts.lr, (0.9, 0.999))
    return {name: torch.optim.AdamW(m.parameters(), lr=lr, betas=betas, weight_decay=opts.weight_decay)
            for name, m in _trainable(net).items()}  # fmt: skip


def _resume(run: Path, fresh: dict, net, optimizers) -> dict:
    config = read_config(run)
    for key in ("model", "data"):
        if config.get(key) != json.loads(json.dumps(fresh[key])):  # as stored: tuples become lists
            raise ValueError(f"--resume: the run in {str(run)!r} has a different {key} ({config.get(key)!r})")
    net.load_state_dict(load_weights(run))
    if optimizers:
        states = load_weights(run, "optimizer.pt")
        for name, opt in optimizers.items():
            opt.load_state_dict(states[name])
    config["train"] = fresh["train"]
    return config


def _step(net, ddp, optimizers, train: Split, rows, refs, candidates, generator, device) -> float:
    x = train.states[rows].to(device)
    target = train.targets(rows, device)
    if isinstance(net, CGAN):
        return _gan_step(net, ddp, optimizers, x, target, generator)
    opt = optimizers["model"]
    module = ddp.get("model", net)
    if isinstance(net, KNNFlow):
        ref_states, ref_images = refs.gather(_draw(candidates[rows], net.k, generator), device)
        out = module(x, ref_states, ref_images)
    else:
        out = module(x)
    loss = F.mse_loss(out, target)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def _gan_step(net: CGAN, ddp, optimizers, x, target, generator) -> float:
    G = ddp.get("generator", net.generator)
    D = ddp.get("discriminator", net.discriminator)
    xn = net.normalizer(x)
    noisy = xn + net.condition_noise * torch.randn(xn.shape, generator=generator).to(x.device)
    z = torch.randn(len(x), net.latent, generator=generator).to(x.device)
    fake = torch.sigmoid(G(torch.cat([noisy, z], dim=1)))
    # Discriminator: real (with a noisy condition) against fake, in one pass (DDP counts passes).
    d_real, d_fake = D(torch.cat([target, fake.detach()]), torch.cat([noisy, noisy])).chunk(2)
    d_loss = F.binary_cross_entropy_with_logits(d_real, torch.ones_like(d_real)) + \
        F.binary_cross_entropy_with_logits(d_fake, torch.zeros_like(d_fake))  # fmt: skip
    optimizers["discriminator"].zero_grad(set_to_none=True)
    d_loss.backward()
    optimizers["discriminator"].step()
    # Generator: the non-saturating loss.
    g_out = D(fake, noisy)
    g_loss = F.binary_cross_entropy_with_logits(g_out, torch.ones_like(g_out))
    optimizers["generator"].zero_grad(set_to_none=True)
    g_loss.backward()
    optimizers["generator"].step()
    return float(F.mse_loss(fake.detach(), target))


@torch.no_grad()
def _validate(net, val: Split, device: torch.device, batch_size: int = 64) -> float:
    """Mean pixel L2 on the validation frames with the model's own prediction path."""
    net.eval()
    total = 0.0
    for rows in torch.arange(len(val)).split(batch_size):
        total += float(F.mse_loss(net.render(val.states[rows].to(device)), val.targets(rows, device), reduction="sum"))
    net.train()
    return total / (len(val) * 3 * val.images.shape[1] * val.images.shape[2])

