"""Torch operators over perceptcore's C++ core; the only module that calls ``perceptcore._core``.

Each kernel is an operator of the ``perceptcore`` namespace, defined through a
``torch.library.Library`` with its CPU kernel and a fake kernel, so it traces under
``torch.compile(fullgraph=True)``. (``torch.library.custom_op`` would do the same, but its
kernels' first call imports ``torch._dynamo``, one to two seconds of every process's first
frame.) The warp's backward and forward-mode (JVP) kernels are operators too, with vmap rules.
Because an operator's ``register_autograd`` gives silent zero tangents under
``torch.func.jvp``/``jacfwd``, :func:`warp` runs through an ``autograd.Function`` with
``backward``, ``jvp`` and a generated vmap rule in eager mode and calls the operator only while
compiling. Tensors on other devices than the CPU take the pure-torch path in
``perceptcore._pure_torch``, which has the same semantics.
"""

from __future__ import annotations

import itertools
import weakref

import numpy as np
import torch
from torch import Tensor

from . import _core, _pure_torch
from ._checks import (
    as_tensor,
    check_finite,
    check_positive_float,
    check_positive_int,
    check_same,
    check_tensor,
    describe,
)

__all__ = ["NeighborIndex", "kalman_update", "warp", "warp_jvp"]

_PADDINGS = {"border": 0, "zeros": 1}


def _num_threads() -> int:
    return torch.get_num_threads()


def _padding_code(padding: str) -> int:
    if padding not in _PADDINGS:
        raise ValueError(f"padding must be one of {sorted(_PADDINGS)}, got {padding!r}")
    return _PADDINGS[padding]


def _np(x: Tensor) -> np.ndarray:
    """A zero-copy NumPy view of a CPU tensor (made contiguous first if it is not)."""
    return x.detach().contiguous().numpy()


_library = torch.library.Library("perceptcore", "DEF")


def _operator(schema: str):
    """Defines ``perceptcore::NAME`` by its schema; the decorated function is its CPU kernel.
    Returns the operator (an ``OpOverload``); its fake kernel follows with
    ``torch.library.register_fake``."""

    def define(kernel):
        name = schema.split("(", 1)[0]
        _library.define(schema)
        _library.impl(name, kernel, "CPU")
        return getattr(torch.ops.perceptcore, name).default

    return define


# ----------------------------------------------------------------------------------------------
# warp


@_operator("warp_bilinear(Tensor image, Tensor flow, str padding) -> Tensor")
def _warp_bilinear(image: Tensor, flow: Tensor, padding: str) -> Tensor:
    image = image.contiguous()
    out = torch.empty_like(image)
    _core.warp_bilinear(_np(image), _np(flow), out.numpy(), _padding_code(padding), _num_threads())
    return out


@torch.library.register_fake(_warp_bilinear)
def _(image: Tensor, flow: Tensor, padding: str) -> Tensor:
    return torch.empty_like(image, memory_format=torch.contiguous_format)


@_operator("warp_bilinear_backward(Tensor grad_out, Tensor image, Tensor flow, str padding) -> (Tensor, Tensor)")
def _warp_bilinear_backward(grad_out: Tensor, image: Tensor, flow: Tensor, padding: str) -> tuple[Tensor, Tensor]:
    image = image.contiguous()
    grad_image = torch.empty_like(image)
    grad_flow = torch.empty_like(flow, memory_format=torch.contiguous_format)
    _core.warp_bilinear_backward(
        _np(grad_out),
        _np(image),
        _np(flow),
        grad_image.numpy(),
        grad_flow.numpy(),
        _padding_code(padding),
        _num_threads(),
    )
    return grad_image, grad_flow


@torch.library.register_fake(_warp_bilinear_backward)
def _(grad_out: Tensor, image: Tensor, flow: Tensor, padding: str) -> tuple[Tensor, Tensor]:
    return (
        torch.empty_like(image, memory_format=torch.contiguous_format),
        torch.empty_like(flow, memory_format=torch.contiguous_format),
    )


@_operator(
    "warp_bilinear_jvp(Tensor image, Tensor flow, Tensor? image_tangent, Tensor? flow_tangent, str padding) -> Tensor"
)
def _warp_bilinear_jvp(
    image: Tensor,
    flow: Tensor,
    image_tangent: Tensor | None,
    flow_tangent: Tensor | None,
    padding: str,
) -> Tensor:
    """Tangents carry a leading dimension V: ``[V, B, C, H, W]`` and ``[V, B, 2, H, W]``."""
    V = (image_tangent if image_tangent is not None else flow_tangent).shape[0]
    out = image.new_empty((V, *image.shape))
    _core.warp_bilinear_jvp(
        _np(image),
        _np(flow),
        None if image_tangent is None else _np(image_tangent),
        None if flow_tangent is None else _np(flow_tangent),
        out.numpy(),
        _padding_code(padding),
        _num_threads(),
    )
    return out


@torch.library.register_fake(_warp_bilinear_jvp)
def _(image, flow, image_tangent, flow_tangent, padding):
    V = (image_tangent if image_tangent is not None else flow_tangent).shape[0]
    return image.new_empty((V, *image.shape))


def _fold_batch(x: Tensor, bdim: int | None, size: int) -> Tensor:
    """Merges a vmap dimension into the leading batch dimension: ``[V, B, ...] -> [V*B, ...]``."""
    x = x.movedim(bdim, 0) if bdim is not None else x.expand(size, *x.shape)
    return x.reshape(size * x.shape[1], *x.shape[2:])


@torch.library.register_vmap("perceptcore::warp_bilinear")
def _(info, in_dims, image, flow, padding):
    V = info.batch_size
    out = _warp_bilinear(_fold_batch(image, in_dims[0], V), _fold_batch(flow, in_dims[1], V), padding)
    return out.view(V, -1, *out.shape[1:]), 0


@torch.library.register_vmap("perceptcore::warp_bilinear_backward")
def _(info, in_dims, grad_out, image, flow, padding):
    V = info.batch_size
    gi, gf = _warp_bilinear_backward(
        *(_fold_batch(x, d, V) for x, d in zip((grad_out, image, flow), in_dims[:3])), padding
    )
    return (gi.view(V, -1, *gi.shape[1:]), gf.view(V, -1, *gf.shape[1:])), (0, 0)


@torch.library.register_vmap("perceptcore::warp_bilinear_jvp")
def _(info, in_dims, image, flow, image_tangent, flow_tangent, padding):
    V = info.batch_size
    image_dim, flow_dim, ti_dim, tf_dim = in_dims[:4]

    def batched_tangent(t, d):  # -> [V, T, B, ...]
        if t is None:
            return None
        return t.movedim(d, 0) if d is not None else t.expand(V, *t.shape)

    ti = batched_tangent(image_tangent, ti_dim)
    tf = batched_tangent(flow_tangent, tf_dim)
    if image_dim is None and flow_dim is None:
        # The common jacfwd case: one primal, many tangents; the sampling weights are shared.
        def merge(t):
            return None if t is None else t.reshape(-1, *t.shape[2:])

        out = _warp_bilinear_jvp(image, flow, merge(ti), merge(tf), padding)
        return out.view(V, -1, *out.shape[1:]), 0

    def fold_tangent(t):  # [V, T, B, ...] -> [T, V*B, ...]
        if t is None:
            return None
        t = t.transpose(0, 1)
        return t.reshape(t.shape[0], -1, *t.shape[3:])

    out = _warp_bilinear_jvp(
        _fold_batch(image, image_dim, V),
        _fold_batch(flow, flow_dim, V),
        fold_tangent(ti),
        fold_tangent(tf),
        padding,
    )
    return out.view(out.shape[0], V, -1, *out.shape[2:]), 1


def _warp_setup_context(ctx, inputs, output):
    image, flow, padding = inputs
    ctx.save_for_backward(image, flow)
    ctx.padding = padding


def _warp_backward(ctx, grad_out):
    image, flow = ctx.saved_tensors
    grad_image, grad_flow = _warp_bilinear_backward(grad_out, image, flow, ctx.padding)
    return grad_image, grad_flow, None


torch.library.register_autograd(_warp_bilinear, _warp_backward, setup_context=_warp_setup_context)


class _Warp(torch.autograd.Function):
    """Eager-mode warp with reverse mode, forward mode and (generated) vmap, all via the operators."""

    generate_vmap_rule = True

    @staticmethod
    def forward(image, flow, padding):
        return _warp_bilinear(image, flow, padding)

    @staticmethod
    def setup_context(ctx, inputs, output):
        image, flow, padding = inputs
        ctx.save_for_backward(image, flow)
        ctx.save_for_forward(image, flow)
        ctx.padding = padding
        # A tangent of an input that has none stays None, not zeros: the kernels then skip it
        # (jacfwd through a k-NN model differentiates the flow only, never the reference images).
        ctx.set_materialize_grads(False)

    @staticmethod
    def backward(ctx, grad_out):
        if grad_out is None:  # not materialised (see setup_context): nothing flows back
            return None, None, None
        return _warp_backward(ctx, grad_out)

    @staticmethod
    def jvp(ctx, image_tangent, flow_tangent, _):
        image, flow = ctx.saved_tensors
        out = _warp_bilinear_jvp(
            image,
            flow,
            None if image_tangent is None else image_tangent.unsqueeze(0),
            None if flow_tangent is None else flow_tangent.unsqueeze(0),
            ctx.padding,
        )
        return out.squeeze(0)


def warp(image: Tensor, flow: Tensor, padding: str = "border") -> Tensor:
    r"""Warps images by a dense pixel flow with bilinear interpolation.

    .. math:: \text{out}_{b,c,y,x} = \text{bilinear}(\text{image}_{b,c},\; y + f_{b,1,y,x},\; x + f_{b,0,y,x})

    The values equal ``F.grid_sample(image, grid, align_corners=True, padding_mode=padding)`` on
    the grid that ``flow`` describes. Differentiable in ``image`` and ``flow`` in reverse and
    forward mode (``torch.func.jvp``, ``jacfwd``), under ``vmap`` and ``torch.compile``. A sample
    position that is not finite gives NaN in every channel of that pixel.

    Args:
        image: ``[B, C, H, W]`` float32 or float64.
        flow: ``[B, 2, H, W]`` displacement in pixels, channel 0 along x (width), 1 along y.
        padding: ``"border"`` (clamp positions into the image) or ``"zeros"``.

    Returns:
        ``[B, C, H, W]`` warped images, same dtype and device as ``image``.

    Example:
        >>> import torch
        >>> from perceptcore.ops import warp
        >>> image = torch.arange(16.0).view(1, 1, 4, 4)
        >>> flow = torch.zeros(1, 2, 4, 4)
        >>> flow[:, 0] = 1.0  # each pixel reads the one to its right
        >>> warp(image, flow)[0, 0, 0].tolist()  # the last one clamped to the border
        [1.0, 2.0, 3.0, 3.0]
    """
    check_tensor(image, "image", (None, None, None, None))
    B, _, H, W = image.shape
    check_tensor(flow, "flow", (B, 2, H, W))
    check_same("flow", flow, "image", image)
    _padding_code(padding)
    if image.device.type != "cpu" or H < 2 or W < 2:
        # The C++ kernels read 2x2 neighbourhoods; a one-pixel-wide image takes the torch path.
        return _pure_torch.warp_bilinear(image, flow, padding)
    if torch.compiler.is_compiling():
        return _warp_bilinear(image, flow, padding)
    return _Warp.apply(image, flow, padding)


def warp_jvp(image: Tensor, flow: Tensor, flow_tangents: Tensor, padding: str = "border") -> Tensor:
    r"""The warp's derivatives along V flow tangents at once, the image held fixed.

    .. math:: \text{out}_v = \frac{\partial\, \text{warp}(\text{image}, \text{flow})}{\partial\, \text{flow}} \cdot \text{flow\_tangents}_v

    What ``torch.func.vmap`` of ``torch.func.jvp`` of :func:`warp` along the flow gives, with the
    sampling positions and weights computed once for all V tangents and no autograd machinery
    (an EKF's Jacobian: one tangent per joint). Not differentiable itself.

    Args:
        image: ``[B, C, H, W]`` float32 or float64.
        flow: ``[B, 2, H, W]`` displacement in pixels, channel 0 along x (width), 1 along y.
        flow_tangents: ``[V, B, 2, H, W]`` directions of the flow.
        padding: ``"border"`` or ``"zeros"``.

    Returns:
        ``[V, B, C, H, W]`` tangents of the warped images.

    Example:
        >>> import torch
        >>> from perceptcore.ops import warp_jvp
        >>> image = torch.arange(16.0).view(1, 1, 4, 4)  # rising by 4 down each column
        >>> along_y = torch.zeros(1, 1, 2, 4, 4)
        >>> along_y[0, :, 1] = 1.0
        >>> warp_jvp(image, torch.full((1, 2, 4, 4), 0.5), along_y)[0, 0, 0, 0].tolist()
        [4.0, 4.0, 4.0, 4.0]
    """
    check_tensor(image, "image", (None, None, None, None))
    B, _, H, W = image.shape
    check_tensor(flow, "flow", (B, 2, H, W))
    check_tensor(flow_tangents, "flow_tangents", (None, B, 2, H, W))
    check_same("flow", flow, "image", image)
    check_same("flow_tangents", flow_tangents, "image", image)
    _padding_code(padding)
    if image.device.type != "cpu" or H < 2 or W < 2:

        def along(t: Tensor) -> Tensor:
            return torch.func.jvp(lambda f: _pure_torch.warp_bilinear(image, f, padding), (flow,), (t,))[1]

        return torch.func.vmap(along)(flow_tangents)
    return _warp_bilinear_jvp(image, flow, None, flow_tangents, padding)


# ----------------------------------------------------------------------------------------------
# kNN

_indexes: weakref.WeakValueDictionary[int, NeighborIndex] = weakref.WeakValueDictionary()
_handles = itertools.count()


@_operator("knn_distinct(int handle, Tensor queries, int k, Tensor? exclude) -> (Tensor, Tensor)")
def _knn_distinct(handle: int, queries: Tensor, k: int, exclude: Tensor | None) -> tuple[Tensor, Tensor]:
    index = _indexes.get(handle)
    if index is None:
        raise RuntimeError(f"perceptcore::knn_distinct: no live NeighborIndex has handle {handle}")
    q = queries.detach().to(torch.float64).contiguous()
    indices = torch.empty((q.shape[0], k), dtype=torch.int64)
    dist2 = torch.empty((q.shape[0], k), dtype=torch.float64)
    index._core.knn_distinct(
        q.numpy(), k, None if exclude is None else _np(exclude), indices.numpy(), dist2.numpy(), _num_threads()
    )
    return indices, dist2.to(queries.dtype)


@torch.library.register_fake(_knn_distinct)
def _(handle, queries, k, exclude):
    return queries.new_empty((queries.shape[0], k), dtype=torch.int64), queries.new_empty((queries.shape[0], k))


SEARCHES = ("auto", "tree", "trajectories")  # NeighborIndex's searches, in the core's order


class NeighborIndex:
    r"""Exact k-nearest-neighbour search over joint states, at most one result per trajectory.

    Built once: each trajectory's states are cut into short, thin pieces, whole pieces are
    skipped by their boxes and capsules, so along densely sampled trajectories only a few states
    per trajectory are measured. Two searches find the pieces: a KD-tree built by nanoflann over
    their centres (``search="tree"``), fast where many trajectories pass near each other (few
    joints, or many repeats of one motion), or the trajectories one by one in the order of a box
    and a ball around each (``search="trajectories"``), fast where most trajectories lie apart
    from each other (many joints, where a KD-tree's boxes bound little). ``"auto"`` times both on
    some of the index's own states and keeps the faster (:attr:`search` says which). Every search
    is exact and gives the same answers. The index keeps its own copy of the data.
    :meth:`query` returns, for each query, the nearest point of each of the k nearest trajectories
    by squared L2 distance:

    .. math:: \text{dist2}_{q,j} = \min_{i : \text{traj}_i = t_j} \lVert x_q - s_i \rVert^2,
              \quad t_1, \dots, t_k \text{ distinct, ascending}

    Args:
        states: ``[N, n]`` float tensor or array of reference joint states (radians).
        trajectory: ``[N]`` integer trajectory id of each reference state.
        search: ``"auto"``, ``"tree"`` or ``"trajectories"``.

    Example:
        >>> import torch
        >>> from perceptcore.ops import NeighborIndex
        >>> index = NeighborIndex(torch.tensor([[0.0], [0.1], [1.0], [2.0]]), torch.tensor([0, 0, 1, 2]))
        >>> indices, dist2 = index.query(torch.tensor([[0.08]]), k=2)
        >>> indices.tolist()  # the nearest of trajectory 0, then of trajectory 1
        [[1, 2]]
        >>> index.query(torch.tensor([[0.08]]), k=1, exclude=torch.tensor([0]))[0].tolist()
        [[2]]
    """

    def __init__(self, states: Tensor | np.ndarray, trajectory: Tensor | np.ndarray, search: str = "auto") -> None:
        if search not in SEARCHES:
            raise ValueError(f"search must be one of {', '.join(map(repr, SEARCHES))}, got {search!r}")
        states_t = as_tensor(states, "states")
        trajectory_t = as_tensor(trajectory, "trajectory", integer=True)
        if states_t.dim() != 2 or states_t.shape[0] < 1 or states_t.shape[1] < 1:
            raise ValueError(f"states must have shape [N, n] with N, n >= 1, got {describe(states_t)}")
        if trajectory_t.shape != (states_t.shape[0],):
            raise ValueError(
                f"trajectory must have shape [{states_t.shape[0]}] to match states, got {describe(trajectory_t)}"
            )
        self._states = states_t.detach().to("cpu", torch.float64).contiguous().clone()
        self._trajectory = trajectory_t.detach().to("cpu", torch.int64).contiguous().clone()
        check_finite(self._states, "states")
        self._dtype = states_t.dtype
        self._core = _core.NeighborIndex(self._states.numpy(), self._trajectory.numpy(), SEARCHES.index(search))
        self._handle = next(_handles)
        _indexes[self._handle] = self
        self._device_copies: dict[torch.device, tuple[Tensor, Tensor, Tensor]] = {}

    def __len__(self) -> int:
        return self._core.size

    @property
    def dim(self) -> int:
        """Dimension n of the states."""
        return self._core.dim

    @property
    def num_trajectories(self) -> int:
        """Number of distinct trajectory ids."""
        return self._core.num_trajectories

    @property
    def search(self) -> str:
        """The search the index uses, ``"tree"`` or ``"trajectories"``."""
        return "trajectories" if self._core.searches_by_trajectories else "tree"

    @property
    def states(self) -> Tensor:
        """``[N, n]`` the indexed states (float64 copy)."""
        return self._states

    @property
    def trajectory(self) -> Tensor:
        """``[N]`` the trajectory id of each state (int64 copy)."""
        return self._trajectory

    def query(
        self, queries: Tensor | np.ndarray, k: int, *, exclude: Tensor | np.ndarray | None = None
    ) -> tuple[Tensor, Tensor]:
        """Finds the k nearest reference states from distinct trajectories.

        Args:
            queries: ``[M, n]`` float tensor or array of joint states.
            k: number of neighbours, >= 1.
            exclude: optional ``[M]`` integer trajectory id per query whose points are skipped
                (a training sample's own trajectory).

        Returns:
            ``indices [M, k]`` int64 into the reference states and ``dist2 [M, k]`` squared
            distances (dtype of ``queries``), sorted by distance. Where fewer than k trajectories
            are eligible the remaining slots hold index -1 and dist2 inf.
        """
        q = as_tensor(queries, "queries")
        k = check_positive_int(k, "k")
        if q.dim() != 2 or q.shape[1] != self.dim:
            raise ValueError(f"queries must have shape [M, {self.dim}], got {describe(q)}")
        check_finite(q, "queries")
        ex = None
        if exclude is not None:
            ex = as_tensor(exclude, "exclude", integer=True)
            if ex.shape != (q.shape[0],):
                raise ValueError(f"exclude must have shape [{q.shape[0]}] to match queries, got {describe(ex)}")
            ex = ex.to(q.device, torch.int64)
        if q.device.type != "cpu":
            return self._query_pure_torch(q, k, ex)
        return _knn_distinct(self._handle, q, k, ex)

    def _query_pure_torch(self, q: Tensor, k: int, exclude: Tensor | None) -> tuple[Tensor, Tensor]:
        if q.device not in self._device_copies:
            ids, dense = torch.unique(self._trajectory, return_inverse=True)
            self._device_copies[q.device] = (self._states.to(q.device), dense.to(q.device), ids.to(q.device))
        states, dense, ids = self._device_copies[q.device]
        if exclude is not None:
            # Map external ids to dense ones; an id the index does not hold matches nothing.
            pos = torch.searchsorted(ids, exclude).clamp(max=ids.numel() - 1)
            exclude = torch.where(ids[pos] == exclude, pos, torch.full_like(pos, -1))
        indices, dist2 = _pure_torch.knn_distinct(states, dense, q, k, exclude)
        return indices, dist2.to(q.dtype)

    def __repr__(self) -> str:
        return f"NeighborIndex(size={len(self)}, dim={self.dim}, num_trajectories={self.num_trajectories})"


# ----------------------------------------------------------------------------------------------
# Kalman update


@_operator(
    "kalman_update_lowrank(Tensor mean, Tensor cov, Tensor jacobian, Tensor residual, Tensor U, Tensor s, "
    "float sigma2) -> (Tensor, Tensor)"
)
def _kalman_update_lowrank(
    mean: Tensor, cov: Tensor, jacobian: Tensor, residual: Tensor, U: Tensor, s: Tensor, sigma2: float
) -> tuple[Tensor, Tensor]:
    mean_out = torch.empty_like(mean, memory_format=torch.contiguous_format)
    cov_out = torch.empty_like(cov, memory_format=torch.contiguous_format)
    _core.kalman_update_lowrank(
        _np(mean),
        _np(cov),
        _np(jacobian),
        _np(residual),
        _np(U),
        _np(s),
        sigma2,
        mean_out.numpy(),
        cov_out.numpy(),
        _num_threads(),
    )
    return mean_out, cov_out


@torch.library.register_fake(_kalman_update_lowrank)
def _(mean, cov, jacobian, residual, U, s, sigma2):
    return torch.empty_like(mean), torch.empty_like(cov)


def kalman_update(
    mean: Tensor, cov: Tensor, jacobian: Tensor, residual: Tensor, U: Tensor, s: Tensor, sigma2: float
) -> tuple[Tensor, Tensor]:
    r"""The exact EKF measurement update with low-rank plus isotropic pixel noise.

    With :math:`R = U \operatorname{diag}(s) U^\top + \sigma^2 I` and ``residual`` :math:`= z - g(\mu)`:

    .. math:: K = P J^\top (J P J^\top + R)^{-1}, \quad \mu' = \mu + K r, \quad P' = (I - K J) P

    computed in :math:`O(m (n + r)^2)` time through the Woodbury identity, never forming an
    :math:`m \times m` matrix. ``U`` must have orthonormal columns (not checked: that would cost
    more than the update).

    Args:
        mean: ``[n]`` prior state mean.
        cov: ``[n, n]`` prior state covariance.
        jacobian: ``[m, n]`` measurement Jacobian at ``mean``.
        residual: ``[m]`` measurement minus predicted measurement.
        U: ``[m, r]`` orthonormal noise directions (r may be 0). Row-major (C-contiguous) or
            copied to it on every call: ``torch.linalg.qr`` and ``Vh.T`` give column-major ones,
            and at m = 196,608, r = 32 that copy takes three to four times the update.
        s: ``[r]`` noise variances along ``U``, >= 0.
        sigma2: isotropic pixel-noise variance, > 0.

    Returns:
        ``(mean [n], cov [n, n])`` posterior, ``cov`` symmetric; dtype of the inputs.

    Example:
        >>> import torch
        >>> from perceptcore.ops import kalman_update
        >>> f64 = torch.float64
        >>> mean, cov = torch.zeros(1, dtype=f64), torch.eye(1, dtype=f64)
        >>> jacobian = torch.ones(3, 1, dtype=f64)  # three pixels that each see the joint
        >>> residual = torch.full((3,), 0.5, dtype=f64)
        >>> U, s = torch.zeros(3, 0, dtype=f64), torch.zeros(0, dtype=f64)  # isotropic noise only
        >>> mean, cov = kalman_update(mean, cov, jacobian, residual, U, s, 1.0)
        >>> round(mean.item(), 4), round(cov.item(), 4)
        (0.375, 0.25)
    """
    check_tensor(mean, "mean", (None,))
    n = mean.shape[0]
    check_tensor(cov, "cov", (n, n))
    check_tensor(jacobian, "jacobian", (None, n))
    m = jacobian.shape[0]
    check_tensor(residual, "residual", (m,))
    check_tensor(U, "U", (m, None))
    check_tensor(s, "s", (U.shape[1],))
    for name, t in (("cov", cov), ("jacobian", jacobian), ("residual", residual), ("U", U), ("s", s)):
        check_same(name, t, "mean", mean)
    sigma2 = check_positive_float(sigma2, "sigma2")
    check_finite(mean, "mean")
    check_finite(cov, "cov")
    check_finite(s, "s")
    if bool((s < 0).any()):
        raise ValueError(f"s must be >= 0 (noise variances), got min {float(s.min())}")
    if mean.device.type != "cpu":
        return _pure_torch.kalman_update_lowrank(mean, cov, jacobian, residual, U, s, sigma2)
    return _kalman_update_lowrank(mean, cov, jacobian, residual, U, s, sigma2)
