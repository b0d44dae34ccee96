"""Argument checks shared by the public functions: each error names the argument and what it got."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

FLOAT_DTYPES = (torch.float32, torch.float64)


def describe(x: object) -> str:
    """A short description of an argument for error messages: shape and dtype, or its type."""
    if isinstance(x, Tensor | np.ndarray):
        return f"shape {list(x.shape)} and dtype {x.dtype}"
    return f"type {type(x).__name__}"


def as_tensor(x: object, name: str, *, integer: bool = False) -> Tensor:
    """Accepts a torch tensor or a NumPy array (or nested sequence) and returns a tensor."""
    if isinstance(x, Tensor):
        t = x
    elif isinstance(x, np.ndarray | Sequence):
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name} must be a tensor or array, got {describe(x)}") from err
    else:
        raise TypeError(f"{name} must be a tensor or array, got {describe(x)}")
    if integer:
        if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
            raise TypeError(f"{name} must hold integers, got {describe(t)}")
    elif not t.is_floating_point():
        raise TypeError(f"{name} must hold floating-point numbers, got {describe(t)}")
    return t


def check_tensor(x: object, name: str, shape: Sequence[int | None]) -> Tensor:
    """Checks that x is a float32/float64 tensor of the given shape (None matches any size)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {describe(x)}")
    if x.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {describe(x)}")
    expected = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
    if x.dim() != len(shape) or any(s is not None and s != got for s, got in zip(shape, x.shape)):
        raise ValueError(f"{name} must have shape {expected}, got {describe(x)}")
    return x


def check_same(name: str, x: Tensor, reference_name: str, reference: Tensor) -> None:
    """Checks that two tensors share dtype and device."""
    if x.dtype != reference.dtype:
        raise TypeError(f"{name} has dtype {x.dtype} but {reference_name} has {reference.dtype}")
    if x.device != reference.device:
        raise ValueError(f"{name} is on {x.device} but {reference_name} is on {reference.device}")


def check_finite(x: Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values ({describe(x)})")


def check_positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)


def check_positive_float(value: object, name: str) -> float:
    if isinstance(value, Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value}")
    return value
