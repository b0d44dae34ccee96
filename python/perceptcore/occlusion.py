"""Occlusion detection from forward/backward flow symmetry (the paper's Sec. IV-D).

The k-NN-FLOW branch, given (x, x_r), predicts where each pixel of the image at x lies in the
reference image at x_r; with the inputs swapped it gives the flow the other way. A pixel p of o1
that stays visible at x2 comes back to itself, :math:`f_{12}(p) + f_{21}(p + f_{12}(p)) = 0`; a
pixel that the move hides (behind an occluder or another link) lands on something else whose
flow does not point back. Only states are used: no image at x2 is needed.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .models.forward import KNNFlow
from .ops import warp

SAMPLINGS = ("bilinear", "nearest")


def flow_between(model: KNNFlow, x1: Tensor, x2: Tensor) -> Tensor:
    """Flow [2, S, S] in pixels on o1's grid: where each pixel of o1 is in o2."""
    if not isinstance(model, KNNFlow):
        raise ValueError(f"occlusion detection needs a k-NN-FLOW model (it has a flow), got {type(model).__name__}")
    device = model.normalizer.mean.device
    x1, x2 = (torch.as_tensor(x, dtype=torch.float32, device=device).flatten() for x in (x1, x2))
    for name, x in (("x1", x1), ("x2", x2)):
        if len(x) != model.dof:
            raise ValueError(f"{name} must have {model.dof} joints for this model, got {len(x)}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or infinite values")
    with torch.no_grad():
        flow, _ = model.flow_and_confidence(x1.unsqueeze(0), x2.view(1, 1, -1))
    return flow[0, 0].cpu()


def symmetry_error(model: KNNFlow, x1: Tensor, x2: Tensor, slack: int = 0, sampling: str = "bilinear") -> Tensor:
    """|f12(p) + f21(p + f12(p))| [S, S] in pixels, for every pixel p of o1.

    ``slack`` > 0 lets the round trip start from any pixel within ``slack`` pixels (the L-inf
    ball) of where p lands, and keeps the smallest error: a flow a pixel off at the silhouette
    lands on the background, whose flow means nothing, while a hidden pixel lands on a surface
    whose flow points elsewhere all around. ``sampling`` is how f21 is read where p lands:
    ``bilinear``, or ``nearest`` (the nearest pixel's flow). A flow that jumps at a silhouette,
    as the true flow does, is mixed across it by bilinear reading, so that visible pixels at the
    edge seem not to come back."""
    return symmetry_errors(model, x1, x2, (slack,), sampling)[slack]


def symmetry_errors(
    model: KNNFlow, x1: Tensor, x2: Tensor, slacks: tuple[int, ...], sampling: str = "bilinear"
) -> dict[int, Tensor]:
    """:func:`symmetry_error` for each slack in ``slacks``, from one pair of flows and one
    batched warp over the shifts of the largest slack."""
    return round_trip_errors(flow_between(model, x1, x2), flow_between(model, x2, x1), slacks, sampling)


def round_trip_errors(
    f12: Tensor, f21: Tensor, slacks: tuple[int, ...], sampling: str = "bilinear"
) -> dict[int, Tensor]:
    """:func:`symmetry_errors` from the two flows [2, S, S] (any flows: a model's or the truth's)."""
    for slack in slacks:
        if slack < 0 or slack != int(slack):
            raise ValueError(f"slack must be a whole number of pixels >= 0, got {slack}")
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
    reach = int(max(slacks))
    offsets = torch.arange(-reach, reach + 1, dtype=f12.dtype)
    shifts = torch.cartesian_prod(offsets, offsets).flip(1)  # (dx, dy) pairs, [(2 reach + 1)^2, 2]
    landing = f12 + shifts[:, :, None, None]  # each shifted landing point, [shifts, 2, S, S]
    # f21 read there; at whole-pixel displacements the bilinear warp reads single pixels
    back = warp(f21.expand(len(shifts), -1, -1, -1).contiguous(), landing.round() if sampling == "nearest" else landing)
    errors = (landing + back).norm(dim=1)
    spread = shifts.abs().amax(dim=1)
    return {s: errors[spread <= s].amin(dim=0) for s in slacks}


def detect_occlusion(
    model: KNNFlow,
    x1: Tensor,
    x2: Tensor,
    threshold: float = 1.0,
    robot: Tensor | None = None,
    moving: float = 0.5,
    slack: int = 0,
    sampling: str = "bilinear",
) -> Tensor:
    """Robot pixels of o1 predicted hidden at x2: bool [S, S].

    Args:
        model: a k-NN-FLOW forward model.
        x1, x2: joint states [n] (radians).
        threshold: symmetry error, in pixels, above which a pixel counts as occluded.
        robot: bool [S, S], the robot's pixels in o1 (a store's mask); None: the pixels whose
            flow to x2 is longer than ``moving`` pixels.
        slack: pixels of slack in the round trip (see :func:`symmetry_error`).
        sampling: how the back flow is read, ``bilinear`` or ``nearest`` (see :func:`symmetry_error`).
    """
    f12 = flow_between(model, x1, x2)
    error = round_trip_errors(f12, flow_between(model, x2, x1), (slack,), sampling)[slack]
    if robot is None:
        robot = f12.norm(dim=0) > moving
    robot = torch.as_tensor(robot, dtype=torch.bool)
    if robot.shape != error.shape:
        raise ValueError(f"robot mask must be [{error.shape[0]}, {error.shape[1]}], got {list(robot.shape)}")
    return robot & (error > threshold)
