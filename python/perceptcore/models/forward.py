"""Forward perceptual models: joint state -> camera image.

- :class:`KNNFlow` (the paper's k-NN-FLOW): the k reference (state, image) pairs nearest to the
  state, from distinct trajectories; one branch network (weights shared over the k) maps the
  state and a reference state to a pixel flow and, for k > 1, a confidence logit map; each
  reference image is warped by its flow and the k warped images are blended per pixel by a
  softmax over the confidences.
- :class:`Deconv`: the same trunk painting RGB directly (Dosovitskiy / Tatarchenko style).
- :class:`CGAN`: a DCGAN-style generator and discriminator conditioned on the joint vector.
- :class:`NearestNeighbor`: the image of the nearest reference state.

Every model has ``predict(states [T, n]) -> images [T, 3, H, W]`` in [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..data.paging import StoreFrames, frames_of
from ..ops import NeighborIndex, warp, warp_jvp
from ..settings import as_image_size, size_text
from .presets import TrunkConfig, start_grid


def float32_region(like: Tensor):
    """Autocast switched off on ``like``'s device while it is on (a no-op otherwise): for the
    layers whose outputs bfloat16 would round coarser than the errors that matter."""
    device = like.device.type
    if device in ("cpu", "cuda") and torch.is_autocast_enabled(device):
        return torch.autocast(device, enabled=False)
    return nullcontext()


class StateNormalizer(nn.Module):
    """Maps joint states to roughly unit scale with the reference set's mean and spread."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n))
        self.register_buffer("scale", torch.ones(n))

    def fit(self, states: Tensor) -> None:
        self.mean.copy_(states.mean(0))
        self.scale.copy_(states.std(0).clamp_min(1e-3) if len(states) > 1 else torch.ones_like(self.scale))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.scale


class Trunk(nn.Module):
    """Vector [B, d] -> map [B, out_channels, H, W] (see :class:`TrunkConfig`)."""

    def __init__(self, in_features: int, out_channels: int, config: TrunkConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = in_features
        for hidden in config.fc:
            layers += [nn.Linear(width, hidden), nn.LeakyReLU(0.2)]
            width = hidden
        _, h, w = start_grid(config.image_size)
        layers += [nn.Linear(width, config.bottleneck * h * w), nn.LeakyReLU(0.2)]
        self.fc = nn.Sequential(*layers)
        self.start = (config.bottleneck, h, w)
        stages: list[nn.Module] = []
        channels = config.bottleneck
        for out in config.channels:
            stages += [
                nn.ConvTranspose2d(channels, out, 4, stride=2, padding=1),
                nn.LeakyReLU(0.2),
                nn.Conv2d(out, out, 3, padding=1),
                nn.LeakyReLU(0.2),
            ]
            channels = out
        self.up = nn.Sequential(*stages)
        self.head = nn.Conv2d(channels, out_channels, 3, padding=1)
        for layer in [*self.fc, *self.up, self.head]:
            _he_init(layer)

    def forward(self, v: Tensor) -> Tensor:
        h = self.up(self.fc(v).view(len(v), *self.start))
        # The last convolution stays float32 under a bfloat16 autocast: bfloat16 would round a
        # flow of 8 px to 1/16 px and a pixel near 1 to 1/256.
        with float32_region(h):
            return self.head(h.to(v.dtype))

    @torch.no_grad()
    def jvp(self, v: Tensor, tangents: Tensor) -> tuple[Tensor, Tensor]:
        """(out [B, C, H, W], out_tangents [V, B, C, H, W]) for inputs v [B, d] and V input
        tangents [V, B, d]: forward-mode AD by hand. The trunk is piecewise linear (linear layers,
        convolutions, leaky ReLUs), so a tangent takes each layer's linear part, without its bias,
        and the slopes of the primal's activations. Primal and tangents run as one batch, a layer
        call each: about half the time of ``vmap`` over ``torch.func.jvp``, whose convolutions also
        run against zero weight tangents. In the trunk's dtype: for the EKF, not under autocast."""
        B = len(v)
        y = torch.cat([v.unsqueeze(0), tangents]).flatten(0, 1)
        for layer in self.fc:
            y = _layer_jvp(layer, y, B)
        y = y.view(len(y), *self.start)
        for layer in self.up:
            y = _layer_jvp(layer, y, B)
        y = _layer_jvp(self.head, y, B).unflatten(0, (-1, B))
        return y[0], y[1:]


def _he_init(layer: nn.Module, slope: float = 0.2) -> None:
    """He initialisation for the leaky ReLUs that follow, zero biases: every layer keeps the
    variance of its input. PyTorch's default (uniform with a third of that variance) halves the
    signal's spread at each of a trunk's 13 layers, so an untrained trunk's output hardly varies
    with the state: a model first learnt a constant image and, where the robot covers little of
    the frame, never got past it (docs/design.md)."""
    if isinstance(layer, nn.ConvTranspose2d):
        # Each output pixel sums in_channels x (kernel / stride)^2 inputs.
        k, stride = layer.kernel_size[0], layer.stride[0]
        fan_in = layer.in_channels * (k // stride) ** 2
        nn.init.normal_(layer.weight, std=math.sqrt(2 / (1 + slope**2) / fan_in))
    elif isinstance(layer, nn.Linear | nn.Conv2d):
        nn.init.kaiming_normal_(layer.weight, a=slope, nonlinearity="leaky_relu")
    else:
        return
    nn.init.zeros_(layer.bias)


def _layer_jvp(layer: nn.Module, y: Tensor, B: int) -> Tensor:
    """One layer of :meth:`Trunk.jvp` on y [(1 + V) B, ...], the primal in its first B rows."""
    if isinstance(layer, nn.LeakyReLU):  # in place: y is the previous layer's fresh output
        groups = y.unflatten(0, (-1, B))
        groups.mul_(torch.full_like(groups[0], layer.negative_slope).masked_fill_(groups[0] > 0, 1.0))
        return y
    if isinstance(layer, nn.Linear):
        y = nn.functional.linear(y, layer.weight)
        bias = layer.bias
    elif isinstance(layer, nn.Conv2d):
        y = layer._conv_forward(y, layer.weight, None)
        bias = layer.bias.view(-1, 1, 1)
    elif isinstance(layer, nn.ConvTranspose2d):
        y = nn.functional.conv_transpose2d(
            y, layer.weight, None, layer.stride, layer.padding, layer.output_padding, layer.groups, layer.dilation
        )
        bias = layer.bias.view(-1, 1, 1)
    else:
        raise TypeError(f"Trunk.jvp has no rule for {type(layer).__name__}")
    y[:B] += bias
    return y


class ReferenceSet:
    """The reference (state, image) pairs a k-NN model draws from, with their NeighborIndex.

    ``images`` stay uint8 [N, H, W, 3] as stored (a 64 px set of 10k frames is 123 MB) and are
    converted per batch."""

    def __init__(self, states: Tensor, images: Tensor, trajectory: Tensor) -> None:
        if not (len(states) == len(images) == len(trajectory)) or len(states) == 0:
            raise ValueError(
                f"a reference set needs matching, non-empty states, images and trajectory; got "
                f"{len(states)}, {len(images)}, {len(trajectory)}"
            )
        self.states = states.float()
        self.images = images
        self.trajectory = trajectory
        self.index = NeighborIndex(self.states, trajectory)

    @staticmethod
    def from_dataset(dataset, memory: int | None = None) -> ReferenceSet:
        """All frames of a :class:`perceptcore.data.PerceptDataset` split; their images in
        memory where they take at most ``memory`` bytes (None: always), else read from the store
        as batches ask for them (:class:`perceptcore.data.paging.StoreFrames`)."""
        return ReferenceSet(dataset.states, frames_of(dataset, memory), dataset.trajectory)

    @property
    def paged(self) -> bool:
        """Whether the images are read from the store rather than held."""
        return isinstance(self.images, StoreFrames)

    def __len__(self) -> int:
        return len(self.states)

    def neighbours(self, states: Tensor, k: int, exclude: Tensor | None = None) -> Tensor:
        """Indices [B, k] of the k nearest references from distinct trajectories."""
        indices, _ = self.index.query(states.detach().cpu().float(), k, exclude=exclude)
        if bool((indices < 0).any()):
            raise ValueError(f"the reference set has fewer than k = {k} eligible trajectories")
        return indices

    def gather(
        self, indices: Tensor, device: torch.device, dtype: torch.dtype = torch.float32
    ) -> tuple[Tensor, Tensor]:
        """(states [B, k, n], images [B, k, 3, H, W] in [0, 1]) of reference indices [B, k]."""
        flat = indices.reshape(-1)
        images = self.images[flat].to(device).permute(0, 3, 1, 2).to(dtype).div_(255)
        B, k = indices.shape
        return self.states[flat].to(device, dtype).view(B, k, -1), images.view(B, k, *images.shape[1:])


class ForwardModel(nn.Module):
    """Common interface: ``predict(states)`` in batches, without gradients."""

    kind = "forward"

    def forward(self, x: Tensor) -> Tensor:
        return self.render(x)

    def measurement_function(self, x: Tensor) -> Callable[[Tensor], Tensor]:
        """g(v) -> image [3, H, W] for one state v [n], differentiable in v (for the EKF's
        Jacobian), with anything that is not (a k-NN model's choice of references) fixed at x.
        A model may also have ``image_jacobian(x) -> (g(x) [3, H, W], dg/dx [n, 3, H, W])``, the
        same derivatives faster than ``torch.func.jacfwd`` of g, which the EKF then uses."""
        return lambda v: self.render(v.unsqueeze(0))[0]

    @torch.no_grad()
    def predict(self, states: Tensor | np.ndarray, batch_size: int = 64) -> Tensor:
        """Images [T, 3, H, W] in [0, 1] for joint states [T, n] (radians)."""
        states = torch.as_tensor(states, dtype=torch.float32)
        if states.dim() != 2 or states.shape[1] != self.dof:
            raise ValueError(f"states must have shape [T, {self.dof}], got {list(states.shape)}")
        if not bool(torch.isfinite(states).all()):
            raise ValueError("states contain NaN or infinite values")
        was_training = self.training
        if was_training:  # a tracker's model is in eval mode: its overlay's worker thread leaves it so
            self.eval()
        device = next(iter(self.buffers())).device
        try:
            out = [self.render(chunk.to(device)).cpu() for chunk in states.split(batch_size)]
        finally:
            if was_training:
                self.train()
        return torch.cat(out) if out else torch.empty(0, 3, *self.image_size)


@dataclass
class BlendParts:
    """What a k-NN-FLOW image is made of, for B states and k references: the ``image``
    [B, 3, H, W]; each reference's ``flow`` [B, k, 2, H, W] in pixels and its image ``warped``
    by it [B, k, 3, H, W]; the blend's per-pixel ``weights`` [B, k (+1 with paint), H, W] (None
    for k = 1 without painting: the one warped reference is the image); the ``painted`` image
    [B, 3, H, W] where the model paints."""

    image: Tensor
    flow: Tensor
    warped: Tensor
    weights: Tensor | None
    painted: Tensor | None


class KNNFlow(ForwardModel):
    """k-NN-FLOW. ``render(x)`` picks the k nearest references itself; ``blend(x, ref_states,
    ref_images)`` is the differentiable part, for training and for Jacobians in the EKF.

    With ``paint``, a painted image joins the k warped references in the per-pixel softmax
    blend: sigmoid(background + the mean over the k branches of three more output channels),
    its logit the mean of a fourth; ``background`` is a learnt per-pixel logit started at the
    per-pixel median of the reference images (where the robot rarely is). Where a link stood in
    the reference and has left in the target, the model can show the scene behind it, where a
    flow would have to fetch similar-looking background from elsewhere; where the nearest
    references are too far for a flow to carry a thin link over, it can paint the link, as
    DECONV does.

    Args:
        dof: number of joints n.
        k: references blended per image.
        config: trunk sizes.
        flow_scale: the branch's raw output times this is the flow in pixels; with the head
            initialised near zero the untrained model starts as plain k-NN (blended evenly with
            the background where it paints).
        paint: blend a painted image in as well.
    """

    def __init__(
        self, dof: int, k: int, config: TrunkConfig, flow_scale: float | None = None, paint: bool = False
    ) -> None:
        super().__init__()
        self.dof, self.k, self.config = dof, k, config
        self.image_size = config.image_size
        self.flow_scale = float(flow_scale if flow_scale is not None else default_flow_scale(config.image_size))
        self.normalizer = StateNormalizer(dof)
        # Channels: flow x, y; the reference's logit (k > 1 or paint); the painted image's logit
        # and its RGB (paint).
        self.branch = Trunk(3 * dof, 2 + (k > 1 or paint) + 4 * paint, config)
        nn.init.normal_(self.branch.head.weight, std=1e-4)
        nn.init.zeros_(self.branch.head.bias)
        self.background = nn.Parameter(torch.zeros(3, *self.image_size)) if paint else None
        self.references: ReferenceSet | None = None

    def set_references(self, references: ReferenceSet) -> None:
        size = tuple(references.images.shape[1:3])
        if references.states.shape[1] != self.dof or size != self.image_size:
            raise ValueError(
                f"references of shape {list(references.states.shape)} with {size_text(size)} "
                f"images do not fit a {self.dof}-joint {size_text(self.image_size)} model"
            )
        self.references = references
        self.normalizer.fit(references.states)

    @torch.no_grad()
    def start_background(self, references: ReferenceSet, count: int = 1024) -> None:
        """The painted image's background at the per-pixel median of (up to ``count``, evenly
        spaced) reference images, clipped to [0.01, 0.99] where the sigmoid still learns."""
        if self.background is not None:
            rows = torch.linspace(0, len(references) - 1, min(count, len(references))).round().long()
            median = references.images[rows].float().median(dim=0).values / 255
            self.background.copy_(torch.logit(median.permute(2, 0, 1).clamp(0.01, 0.99)))

    def _branch(self, x: Tensor, ref_states: Tensor) -> Tensor:
        """The branch's raw output [B, k, C, H, W] for states x [B, n] and ref_states [B, k, n]."""
        B, k, n = ref_states.shape
        xn = self.normalizer(x).unsqueeze(1).expand(B, k, n)
        rn = self.normalizer(ref_states)
        out = self.branch(torch.cat([xn, rn, xn - rn], dim=-1).reshape(B * k, 3 * n))
        return out.view(B, k, *out.shape[1:])

    def flow_and_confidence(self, x: Tensor, ref_states: Tensor) -> tuple[Tensor, Tensor | None]:
        """Flow [B, k, 2, H, W] in pixels and the references' confidence logits [B, k, H, W]
        (None for k = 1 without painting)."""
        out = self._branch(x, ref_states)
        return out[:, :, :2] * self.flow_scale, out[:, :, 2] if out.shape[2] > 2 else None

    def blend(self, x: Tensor, ref_states: Tensor, ref_images: Tensor) -> Tensor:
        """Images [B, 3, H, W] for states x [B, n] from references ([B, k, n], [B, k, 3, H, W])."""
        return self.explain(x, ref_states, ref_images).image

    def explain(self, x: Tensor, ref_states: Tensor, ref_images: Tensor) -> BlendParts:
        """:meth:`blend` with what it is made of (:class:`BlendParts`)."""
        out = self._branch(x, ref_states)
        B, k = ref_states.shape[:2]
        H, W = self.image_size
        flow = (out[:, :, :2] * self.flow_scale).reshape(B * k, 2, H, W)
        warped = warp(ref_images.reshape(B * k, 3, H, W), flow).view(B, k, 3, H, W)
        flow = flow.view(B, k, 2, H, W)
        if out.shape[2] == 2:
            return BlendParts(warped[:, 0], flow, warped, None, None)
        logits, candidates, painted = out[:, :, 2], warped, None
        if self.background is not None:
            painted = torch.sigmoid(self.background + out[:, :, 4:7].mean(1)).to(warped.dtype)
            logits = torch.cat([logits, out[:, :, 3].mean(1, keepdim=True)], dim=1)
            candidates = torch.cat([warped, painted.unsqueeze(1)], dim=1)
        weights = torch.softmax(logits, dim=1)
        return BlendParts((weights.unsqueeze(2) * candidates).sum(1), flow, warped, weights, painted)

    def forward(self, x: Tensor, ref_states: Tensor | None = None, ref_images: Tensor | None = None) -> Tensor:
        """:meth:`blend` with the given references, else :meth:`render`."""
        return self.render(x) if ref_states is None else self.blend(x, ref_states, ref_images)

    def _refs(self) -> ReferenceSet:
        if self.references is None:
            raise RuntimeError("this KNNFlow has no reference set; call set_references() (load() does)")
        return self.references

    def render(self, x: Tensor) -> Tensor:
        refs = self._refs()
        ref_states, ref_images = refs.gather(refs.neighbours(x, self.k), x.device, x.dtype)
        return self.blend(x, ref_states, ref_images)

    def measurement_function(self, x: Tensor) -> Callable[[Tensor], Tensor]:
        refs = self._refs()
        ref_states, ref_images = refs.gather(refs.neighbours(x.unsqueeze(0), self.k), x.device, x.dtype)
        return lambda v: self.blend(v.unsqueeze(0), ref_states, ref_images)[0]

    @torch.no_grad()
    def image_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(image [3, H, W], d image / d x [n, 3, H, W]) at one state x [n], the references
        fixed at x's: the branch by :meth:`Trunk.jvp`, the warp by :func:`~perceptcore.warp_jvp`,
        the softmax blend by its derivative."""
        refs = self._refs()
        ref_states, ref_images = refs.gather(refs.neighbours(x.unsqueeze(0), self.k), x.device, x.dtype)
        ref_states, ref_images = ref_states[0], ref_images[0]  # [k, n], [k, 3, H, W]
        k, n = ref_states.shape
        xn = self.normalizer(x).expand(k, n)
        rn = self.normalizer(ref_states)
        # The branch input (xn, rn, xn - rn) moves along joint j by (e_j, 0, e_j) / scale_j.
        step = torch.diag(1 / self.normalizer.scale).to(x.dtype).unsqueeze(1).expand(n, k, n)
        out, tangents = self.branch.jvp(
            torch.cat([xn, rn, xn - rn], dim=-1), torch.cat([step, torch.zeros_like(step), step], dim=-1)
        )
        flow, flow_tangents = out[:, :2] * self.flow_scale, tangents[:, :, :2] * self.flow_scale
        warped = warp(ref_images, flow)  # [k, 3, H, W]
        warped_tangents = warp_jvp(ref_images, flow, flow_tangents)  # [n, k, 3, H, W]
        if out.shape[1] == 2:
            return warped[0], warped_tangents[:, 0]
        logits, logit_tangents = out[:, 2], tangents[:, :, 2]  # [k, H, W], [n, k, H, W]
        if self.background is not None:
            painted = torch.sigmoid(self.background.to(out.dtype) + out[:, 4:7].mean(0))  # [3, H, W]
            painted_tangents = painted * (1 - painted) * tangents[:, :, 4:7].mean(1)  # [n, 3, H, W]
            logits = torch.cat([logits, out[:, 3].mean(0, keepdim=True)])
            logit_tangents = torch.cat([logit_tangents, tangents[:, :, 3].mean(1, keepdim=True)], dim=1)
            warped = torch.cat([warped, painted.unsqueeze(0)])
            warped_tangents = torch.cat([warped_tangents, painted_tangents.unsqueeze(1)], dim=1)
        weights = torch.softmax(logits, dim=0)  # [k (+ 1), H, W]
        weight_tangents = weights * (logit_tangents - (weights * logit_tangents).sum(1, keepdim=True))
        image = (weights.unsqueeze(1) * warped).sum(0)
        jacobian = (weight_tangents.unsqueeze(2) * warped + weights.unsqueeze(1) * warped_tangents).sum(1)
        return image, jacobian


class PaintedImage(nn.Module):
    """sigmoid(trunk(v) + background): a trunk that paints RGB in [0, 1] over a learnt per-pixel
    logit, the background. :meth:`start_at` sets the background to the logit of the mean
    training image and shrinks the trunk's last layer, so that an untrained painter outputs that
    image. Started from sigmoid(trunk(v)) alone, the first Adam steps pushed every pixel towards
    the bright background together, the logits overshot to about +70, the sigmoid saturated and
    its gradient vanished: on a robot covering 2% of the frame the model stayed a white image
    (loss 0.031 against 0.0012 for the mean image)."""

    def __init__(self, in_features: int, config: TrunkConfig) -> None:
        super().__init__()
        self.trunk = Trunk(in_features, 3, config)
        self.background = nn.Parameter(torch.zeros(3, *config.image_size))

    @torch.no_grad()
    def start_at(self, mean_image: Tensor) -> None:
        """mean_image [3, H, W] in [0, 1]; clipped to [0.01, 0.99], where the sigmoid still learns."""
        self.background.copy_(torch.logit(mean_image.clamp(0.01, 0.99)))
        nn.init.normal_(self.trunk.head.weight, std=1e-4)
        nn.init.zeros_(self.trunk.head.bias)

    def forward(self, v: Tensor) -> Tensor:
        return torch.sigmoid(self.trunk(v) + self.background)

    def jacobian(self, xn: Tensor, scale: Tensor, extra: int = 0) -> tuple[Tensor, Tensor]:
        """(image, d image / d x) at one normalised state xn [n] followed by ``extra`` zero
        inputs, by :meth:`Trunk.jvp`; xn = (x - mean) / scale moves along joint j by 1 / scale_j."""
        with torch.no_grad():
            step = torch.diag(1 / scale).to(xn.dtype)
            v = torch.cat([xn, xn.new_zeros(extra)]).unsqueeze(0)
            out, tangents = self.trunk.jvp(v, torch.cat([step, step.new_zeros(len(step), extra)], dim=1).unsqueeze(1))
            image = torch.sigmoid(out[0] + self.background)
            return image, image * (1 - image) * tangents[:, 0]


def _upgrade_painter(state_dict: dict, old: str, new: str, size: tuple[int, int]) -> None:
    """Moves the trunk weights of a model saved before :class:`PaintedImage` (under ``old``) to
    the painter under ``new`` and gives it the zero background it had, in place."""
    moved = [key for key in state_dict if key.startswith(old) and key[len(old) :].split(".")[0] in ("fc", "up", "head")]
    for key in moved:
        state_dict[f"{new}trunk.{key[len(old) :]}"] = state_dict.pop(key)
    if moved and f"{new}background" not in state_dict:
        state_dict[f"{new}background"] = torch.zeros(3, *size)


class Deconv(ForwardModel):
    """State -> RGB with the same trunk, as a :class:`PaintedImage`."""

    def _load_from_state_dict(self, state_dict, prefix, *args) -> None:
        _upgrade_painter(state_dict, f"{prefix}trunk.", f"{prefix}painter.", self.image_size)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def __init__(self, dof: int, config: TrunkConfig) -> None:
        super().__init__()
        self.dof, self.config, self.image_size = dof, config, config.image_size
        self.normalizer = StateNormalizer(dof)
        self.painter = PaintedImage(dof, config)

    def render(self, x: Tensor) -> Tensor:
        return self.painter(self.normalizer(x))

    def image_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(image [3, H, W], d image / d x [n, 3, H, W]) at one state x [n], by :meth:`Trunk.jvp`."""
        return self.painter.jacobian(self.normalizer(x), self.normalizer.scale)


class Discriminator(nn.Module):
    """DCGAN discriminator: strided convolutions down to at most 4 cells a side, then the joint vector joins the
    features in a fully-connected layer; one real/fake logit per image. No batch norm: with it,
    the discriminator told real from fake by the statistics of the batch it was shown (real and
    fake together when it learns, fake alone when it teaches the generator) and the generator
    learnt nothing. Its layers are spectrally normalised (Miyato et al. 2018), which bounds the
    gradient it hands the generator (at most 2 per image, in [0, 1] pixels), so that a fixed
    weight on the generator's L2 term keeps that term in charge."""

    def __init__(self, dof: int, image_size: tuple[int, int], width: int = 32) -> None:
        super().__init__()
        sn = nn.utils.parametrizations.spectral_norm
        layers: list[nn.Module] = []
        channels, (h, w), out = 3, image_size, width
        while max(h, w) > 4 and min(h, w) >= 2:  # each convolution halves both sides (rounding down)
            layers += [sn(nn.Conv2d(channels, out, 4, stride=2, padding=1)), nn.LeakyReLU(0.2)]
            channels, h, w, out = out, h // 2, w // 2, min(2 * out, 256)
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(sn(nn.Linear(channels * h * w + dof, 256)), nn.LeakyReLU(0.2), sn(nn.Linear(256, 1)))

    def forward(self, image: Tensor, xn: Tensor) -> Tensor:
        f = self.features(image * 2 - 1).flatten(1)
        return self.head(torch.cat([f, xn], dim=1)).squeeze(1)


class CGAN(ForwardModel):
    """Joint-conditioned GAN. The generator is the trunk (state [+ latent noise] -> RGB); during
    training Gaussian noise of std ``condition_noise`` (in normalised units) on the condition
    stabilises the adversarial game, as the paper describes. No latent noise by default
    (``latent`` 0): the image is a function of the state, and latent inputs beside the joints
    made the generator learn slower. ``l2`` is how many times the adversarial term the
    generator's pixel L2 term weighs (0: the pure adversarial loss). The default, 1e5, is what
    it takes: a batch's mean squared error hands each image a gradient some thousand times
    smaller than the discriminator's can be, and with less the generator drifted away from the
    images (docs/design.md)."""

    def __init__(
        self, dof: int, config: TrunkConfig, latent: int = 0, condition_noise: float = 0.05, l2: float = 1e5
    ) -> None:
        super().__init__()
        self.dof, self.config, self.image_size = dof, config, config.image_size
        self.latent, self.condition_noise, self.l2 = latent, condition_noise, l2
        self.normalizer = StateNormalizer(dof)
        self.generator = PaintedImage(dof + latent, config)
        self.discriminator = Discriminator(dof, config.image_size)

    def _load_from_state_dict(self, state_dict, prefix, *args) -> None:
        _upgrade_painter(state_dict, f"{prefix}generator.", f"{prefix}generator.", self.image_size)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def generate(self, xn: Tensor, z: Tensor | None = None) -> Tensor:
        if z is None:
            z = torch.zeros(len(xn), self.latent, device=xn.device)  # the mode, for prediction
        return self.generator(torch.cat([xn, z], dim=1))

    def render(self, x: Tensor) -> Tensor:
        return self.generate(self.normalizer(x))

    def image_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(image [3, H, W], d image / d x [n, 3, H, W]) at one state x [n], the latent at its mode."""
        return self.generator.jacobian(self.normalizer(x), self.normalizer.scale, self.latent)


class NearestNeighbor(ForwardModel):
    """The image of the nearest reference state: the non-parametric baseline."""

    def __init__(self, dof: int, image_size: int | tuple[int, int]) -> None:
        super().__init__()
        self.dof, self.image_size = dof, as_image_size(image_size)
        self.register_buffer("_device_marker", torch.zeros(0))
        self.references: ReferenceSet | None = None

    def set_references(self, references: ReferenceSet) -> None:
        self.references = references

    def measurement_function(self, x: Tensor) -> Callable[[Tensor], Tensor]:
        raise ValueError("1-NN is piecewise constant in the state (its Jacobian is zero): an EKF cannot use it")

    def render(self, x: Tensor) -> Tensor:
        if self.references is None:
            raise RuntimeError("this NearestNeighbor has no reference set; call set_references()")
        _, images = self.references.gather(self.references.neighbours(x, 1), x.device, x.dtype)
        return images[:, 0]


def default_flow_scale(size: tuple[int, int]) -> float:
    """k-NN-FLOW's default flow scale, pixels per unit of the branch's raw output: an eighth of
    the image's longer side."""
    return max(size) / 8
