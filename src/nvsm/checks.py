"""Small argument checks that raise readable errors (in the spirit of kornia's ``KORNIA_CHECK_SHAPE``).

Every public function of the package validates its inputs with these helpers, so that a wrong
shape or a NaN is reported with the name of the offending argument instead of surfacing as an
obscure broadcasting error deep inside a renderer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_shape(x: torch.Tensor, shape: Sequence[str | int], name: str) -> dict[str, int]:
    """Check that ``x`` has the given symbolic shape and return the bound symbols.

    Args:
        x: the tensor to check.
        shape: one entry per dimension: an int (that exact size), a string (a symbol: all
            dimensions with the same symbol must agree), or ``"*"`` (anything).
        name: the argument's name, used in the error message.

    Returns:
        A dict mapping each symbol to the size it was bound to.

    Raises:
        TypeError: if ``x`` is not a tensor.
        ValueError: if the number of dimensions or a size does not match.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != len(shape):
        raise ValueError(f"{name}: expected {len(shape)} dimensions {tuple(shape)}, got shape {tuple(x.shape)}")
    bound: dict[str, int] = {}
    for i, (want, got) in enumerate(zip(shape, x.shape)):
        if want == "*":
            continue
        if isinstance(want, int):
            if got != want:
                raise ValueError(f"{name}: dimension {i} must be {want}, got shape {tuple(x.shape)}")
        else:
            if want in bound and bound[want] != got:
                raise ValueError(f"{name}: dimension {i} ({want}) must equal {bound[want]}, got shape {tuple(x.shape)}")
            bound[want] = got
    return bound


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` if ``x`` holds NaN or infinite values."""
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"{name}: contains {bad} NaN or infinite value(s)")
