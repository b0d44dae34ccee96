"""Training forward models (``perceptcore train forward``).

L2 loss on pixels plus weight decay, Adam (AdamW: decoupled weight decay; the paper's coupled
L2 term, Adam's ``weight_decay``, kept the flow from learning: docs/design.md). A k-NN-FLOW
training sample draws its k references at random from its 10 nearest reference states (distinct
trajectories, never its own trajectory), as the paper does against over-fitting; validation
uses the k nearest. The GAN trains adversarially with a pixel L2 term in the generator's loss
(``--gan-l2``: its weight relative to the adversarial term, default 1e5; 0 gives the pure cGAN);
its validation loss is the pixel L2, as for the other models. The 1-NN baseline has nothing to
learn: it is evaluated and saved.

The splits are read into memory as uint8 (a 64 px split of 20k frames is 245 MB).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel

from ..data import open as open_dataset
from ..data.paging import image_bytes
from ..models.checkpoint import CONV_LAYOUT, build_forward, save_run
from ..models.config import FORWARD_MODELS, Baseline, ForwardModelConfig, RunConfig, TrainOptions
from ..models.forward import CGAN, Deconv, KNNFlow, NearestNeighbor, ReferenceSet, default_flow_scale
from ..models.presets import PRESETS, trunk_preset
from ..settings import SettingError, as_image_size, camera_setting, memory_bytes, setting, widths
from .frames import Split
from .loop import (
    autocast,
    begin_training,
    distributed,
    fit,
    new_run_config,
    prepare_run,
    run_lock,
    seed_everything,
)

CANDIDATES = 10  # references a training sample draws from


@dataclass(frozen=True)
class ForwardSettings:
    """What ``perceptcore train forward`` builds: the model, its preset and the widths that
    override the preset's (:meth:`resolve` makes the run's :class:`ForwardModelConfig`)."""

    model: str = setting(help="the forward model", choices=FORWARD_MODELS)
    k: int = setting(1, "references per image, for knnflow")
    preset: str = setting("small", "network widths", choices=tuple(PRESETS))
    flow_scale: float | None = setting(None, "pixels per unit of raw flow (default the longer side / 8)")
    fc: tuple[int, ...] | None = setting(
        None, "override the preset's FC widths, e.g. 64,128,256,256,512", parse=widths, metavar="W,..."
    )
    bottleneck: int | None = setting(None, "override the channels of the first map (8x8 at 64 px)")
    channels: tuple[int, ...] | None = setting(
        None, "override the up-sampling widths, e.g. 32,16,8", parse=widths, metavar="W,..."
    )
    paint: bool = setting(
        True,
        "k-NN-FLOW blends a painted image (a learnt background and what the network paints on it) in "
        "with the warped references (--no-paint: the paper's model)",
    )
    gan_l2: float = setting(
        1e5, "weight of the GAN generator's pixel L2 term, relative to its adversarial term (0: pure cGAN)"
    )
    train_splits: str = setting(
        "train",
        "splits whose frames are targets (train,reference: the reference frames too, as in the paper, "
        "where the references are a subset of the training set; a k-NN model then draws a frame's "
        "references from other trajectories than its own)",
    )
    camera: str | None = camera_setting()

    def __post_init__(self) -> None:
        if self.model not in FORWARD_MODELS:
            raise ValueError(f"unknown forward model {self.model!r}; choose one of {', '.join(FORWARD_MODELS)}")
        if not 1 <= self.k <= CANDIDATES:
            raise SettingError(f"`k` must be in [1, {CANDIDATES}], got {self.k}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        if self.bottleneck is not None and self.bottleneck < 1:
            raise SettingError(f"`bottleneck` must be >= 1, got {self.bottleneck}")
        if self.flow_scale is not None and not (math.isfinite(self.flow_scale) and self.flow_scale > 0):
            raise SettingError(f"`flow_scale` must be a finite number > 0, got {self.flow_scale}")
        if not (math.isfinite(self.gan_l2) and self.gan_l2 >= 0):
            raise SettingError(f"`gan_l2` must be a finite number >= 0, got {self.gan_l2}")
        if not [s for s in self.train_splits.split(",") if s.strip()]:
            raise SettingError("`train_splits` names no split")

    def resolve(
        self, dof: int, image_size: int | tuple[int, int], reference_split: str = "reference"
    ) -> ForwardModelConfig:
        """The model section for ``dof`` joints and images of ``image_size`` (height, width, or a square's side)."""
        image_size = as_image_size(image_size)
        trunk = None
        if self.model != "nn":
            widths = {"fc": self.fc, "bottleneck": self.bottleneck, "channels": self.channels}
            trunk = dataclasses.replace(
                trunk_preset(self.preset, image_size), **{key: v for key, v in widths.items() if v is not None}
            )
        knn = self.model == "knnflow"
        return ForwardModelConfig(
            model=self.model,
            dof=dof,
            image_size=image_size,
            k=self.k if knn else 1,
            preset=self.preset,
            reference_split=reference_split,
            trunk=trunk,
            flow_scale=(self.flow_scale if self.flow_scale is not None else default_flow_scale(image_size))
            if knn
            else None,
            paint=self.paint and knn,
            l2=self.gan_l2 if self.model == "gan" else 0.0,
            latent=0 if self.model == "gan" else ForwardModelConfig.latent,
        )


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


def train_forward(
    run_dir: str | os.PathLike,
    settings: ForwardSettings,
    *,
    data: str | os.PathLike,
    options: TrainOptions | None = None,
    resume: bool = False,
) -> RunConfig:
    """Trains (or resumes) a forward model into ``run_dir``; returns the run config."""
    opts, run, data, budget, device = begin_training(run_dir, data, options)
    with distributed(device) as (ranks, device), run_lock(run, ranks):
        seed_everything(opts.seed)
        # The frame memory goes to the references first (each sample reads k of them), the
        # training frames get what is left.
        memory = memory_bytes(opts.frame_memory)
        references = open_dataset(data, split="reference", camera=settings.camera)
        refs = ReferenceSet.from_dataset(references, memory)
        left = memory if refs.paged else memory - image_bytes(references)
        train = Split(data, settings.train_splits, camera=settings.camera, memory=max(left, 0))
        val = Split(data, "val", opts.max_val, settings.camera)
        section = settings.resolve(train.states.shape[1], tuple(train.images.shape[1:3]))
        config = new_run_config("forward", section, data, settings.train_splits, train, opts, camera=settings.camera)
        net = build_forward(section)
        baseline = None
        if isinstance(net, KNNFlow | NearestNeighbor):
            net.set_references(refs)
            if isinstance(net, KNNFlow):
                net.start_background(refs)
        else:
            net.normalizer.fit(refs.states)
            mean = train.mean_image()
            (net.painter if isinstance(net, Deconv) else net.generator).start_at(mean)
            baseline = Baseline(_validate_constant(mean, val), "the mean training image")
        net.to(device, memory_format=CONV_LAYOUT)
        optimizers = _optimizers(net, opts)
        config = prepare_run(run, config, net, optimizers, resume)
        if section.model == "nn":  # nothing to learn: validated and saved
            net.eval()
            config.history.append({"epoch": 0, "val_loss": _validate(net, val, device)})
            if ranks.main:
                save_run(run, net, config, optimizers)
            return config
        ddp = {name: DistributedDataParallel(m) for name, m in _trainable(net).items()} if ranks.world > 1 else {}
        candidates = _candidates(refs, train, net.k) if isinstance(net, KNNFlow) else None
        generator = torch.Generator().manual_seed(opts.seed * 1000 + ranks.rank)

        def step(rows: torch.Tensor) -> float:
            return _step(
                net, ddp, optimizers, train, rows, refs, candidates, generator, device, lambda: autocast(opts, device)
            )

        return fit(
            run,
            net,
            optimizers,
            config,
            opts,
            budget,
            ranks,
            len(train),
            step,
            lambda: {"val_loss": _validate(net, val, device)},
            baseline,
            train.prefetch,
        )


def _trainable(net) -> dict[str, torch.nn.Module]:
    if isinstance(net, CGAN):
        return {"generator": net.generator, "discriminator": net.discriminator}
    if isinstance(net, NearestNeighbor):
        return {}
    return {"model": net}


def _optimizers(net, opts: TrainOptions) -> dict[str, torch.optim.Optimizer]:
    # The GAN's discriminator gets DCGAN's settings; its generator keeps --lr, with DCGAN's momentum.
    settings = {"model": (opts.lr, 0.9), "generator": (opts.lr, 0.5), "discriminator": (2e-4, 0.5)}
    return {
        name: torch.optim.AdamW(
            m.parameters(), lr=settings[name][0], betas=(settings[name][1], 0.999), weight_decay=opts.weight_decay
        )
        for name, m in _trainable(net).items()
    }


def _step(net, ddp, optimizers, train: Split, rows, refs, candidates, generator, device, cast) -> float:
    """One optimiser step; ``cast()`` is the forward passes' precision context."""
    x = train.states[rows].to(device)
    target = train.targets(rows, device)
    if isinstance(net, CGAN):
        return _gan_step(net, ddp, optimizers, x, target, generator, cast)
    opt = optimizers["model"]
    module = ddp.get("model", net)
    with cast():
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


def _gan_step(net: CGAN, ddp, optimizers, x, target, generator, cast) -> float:
    G = ddp.get("generator", net.generator)
    D = ddp.get("discriminator", net.discriminator)
    xn = net.normalizer(x)
    noisy = xn + net.condition_noise * torch.randn(xn.shape, generator=generator).to(x.device)
    z = torch.randn(len(x), net.latent, generator=generator).to(x.device)
    with cast():
        fake = G(torch.cat([noisy, z], dim=1))
        # Discriminator: real (with a noisy condition) against fake, in one pass (DDP counts passes).
        d_real, d_fake = D(torch.cat([target, fake.detach()]), torch.cat([noisy, noisy])).float().chunk(2)
    d_loss = F.binary_cross_entropy_with_logits(d_real, torch.ones_like(d_real)) + F.binary_cross_entropy_with_logits(
        d_fake, torch.zeros_like(d_fake)
    )
    optimizers["discriminator"].zero_grad(set_to_none=True)
    d_loss.backward()
    optimizers["discriminator"].step()
    # Generator: the non-saturating loss and the pixel L2 term, their weights scaled to sum to 1.
    # An L1 term (pix2pix's) learnt slower: its gradient is as large for a background pixel off by
    # a hair as for a link painted in the wrong place. The loss's overall scale matters under Adam
    # only through its epsilon, but there it does: L2 weighted x100 rather than x1 learnt slower
    # (docs/design.md).
    with cast():
        g_out = D(fake, noisy).float()
    g_loss = (F.binary_cross_entropy_with_logits(g_out, torch.ones_like(g_out)) + net.l2 * F.mse_loss(fake, target)) / (
        1 + net.l2
    )
    optimizers["generator"].zero_grad(set_to_none=True)
    g_loss.backward()
    optimizers["generator"].step()
    return float(F.mse_loss(fake.detach(), target))


def _validate_constant(image: torch.Tensor, val: Split, batch_size: int = 256) -> float:
    """Mean pixel L2 on the validation frames of always answering ``image`` [3, H, W]."""
    total = 0.0
    for rows in torch.arange(len(val)).split(batch_size):
        total += float((val.targets(rows, torch.device("cpu")) - image).pow(2).sum())
    return total / (len(val) * image.numel())


@torch.no_grad()
def _validate(net, val: Split, device: torch.device, batch_size: int = 64) -> float:
    """Mean pixel L2 on the validation frames with the model's own prediction path."""
    total = 0.0
    for rows in torch.arange(len(val)).split(batch_size):
        total += float(F.mse_loss(net.render(val.states[rows].to(device)), val.targets(rows, device), reduction="sum"))
    return total / (len(val) * 3 * val.images.shape[1] * val.images.shape[2])
