"""Tracker speed at 64x64: EKF updates and inverse-tracker frames per second against their anchors.

Small-preset models with random weights (speed does not depend on what they learnt), a k-NN
model over 2,000 random reference frames, r = 16 pixel-noise directions. Ours (the Jacobian by
the models' ``image_jacobian``: primal and tangents in one batch) against
  * the EKF update with a central-difference Jacobian (2n renders instead of n JVPs), what a
    researcher without forward-mode AD would write;
  * the same update with the Jacobian by ``torch.func.jacfwd`` of the measurement function;
  * for the inverse tracker, the bare CNN on one frame (what the tracker's checks and
    conversions cost on top).
"""

from __future__ import annotations

import torch

from _harness import parser, report, row, setup
from perceptcore import kalman_update
from perceptcore.models import Deconv, InverseCNN, KNNFlow, ReferenceSet, inverse_preset, trunk_preset
from perceptcore.models.checkpoint import CONV_LAYOUT
from perceptcore.tracking import ForwardEKF, InverseTracker, fit_pixel_noise

S, N_REFS, RANK = 64, 2000, 16


def central_difference_update(ekf: ForwardEKF, image: torch.Tensor, eps: float = 1e-3) -> None:
    x = ekf.x.float()
    g = ekf.model.measurement_function(x)
    with torch.no_grad():
        z0 = g(x).reshape(-1).double()
        columns = [(g(x + eps * e) - g(x - eps * e)).reshape(-1) / (2 * eps) for e in torch.eye(len(x))]
    J = torch.stack(columns, 1).double()
    noise = ekf.noise
    kalman_update(ekf.x, ekf.P, J, image.reshape(-1).double() - z0, noise.U, noise.s, noise.sigma2)


class WithoutImageJacobian:
    """A forward model seen without its ``image_jacobian``: linearize falls back to jacfwd."""

    def __init__(self, model) -> None:
        self.model = model

    def __getattr__(self, name: str):
        if name == "image_jacobian":
            raise AttributeError(name)
        return getattr(self.model, name)


def main() -> None:
    args = parser(__doc__).parse_args()
    threads = setup(args)
    torch.manual_seed(0)
    refs = ReferenceSet(
        torch.rand(N_REFS, 4) * 2 - 1, torch.randint(0, 256, (N_REFS, S, S, 3), dtype=torch.uint8), torch.arange(N_REFS)
    )
    knn = KNNFlow(4, 2, trunk_preset("small", S))
    knn.set_references(refs)
    deconv = Deconv(4, trunk_preset("small", S))
    inverse = InverseCNN(4, inverse_preset("small", S))
    noise = fit_pixel_noise(torch.randn(64, 3 * S * S) * 0.05, RANK)
    image = torch.rand(3, S, S)
    rows = []
    for name, model in (("2-NN-FLOW", knn), ("DECONV", deconv)):
        model = model.to(memory_format=CONV_LAYOUT).eval()
        ekf = ForwardEKF(model, noise, torch.zeros(4), 0.01 * torch.eye(4))
        jacfwd_ekf = ForwardEKF(WithoutImageJacobian(model), noise, torch.zeros(4), 0.01 * torch.eye(4))
        rows.append(
            row(
                f"EKF update, {name}",
                lambda ekf=ekf: ekf.update(image),
                "central differences",
                lambda ekf=ekf: central_difference_update(ekf, image),
                args.repeats,
            )
        )
        rows.append(
            row(
                f"EKF update, {name}",
                lambda ekf=ekf: ekf.update(image),
                "torch.func.jacfwd Jacobian",
                lambda e=jacfwd_ekf: e.update(image),
                args.repeats,
            )
        )
    inverse = inverse.to(memory_format=CONV_LAYOUT).eval()
    tracker = InverseTracker(inverse)

    def bare() -> torch.Tensor:
        with torch.no_grad():
            return inverse(image.unsqueeze(0))

    rows.append(
        row("inverse tracker, one frame", lambda: tracker.update(image), "bare CNN forward", bare, args.repeats)
    )
    report(f"Trackers at {S}x{S} ({threads} threads)", rows, args)
    for r in rows[:4:2]:
        print(f"{r['name']}: {1 / r['seconds']:.1f} updates/s")
    print(f"inverse tracker: {1 / rows[4]['seconds']:.1f} frames/s")


if __name__ == "__main__":
    main()
