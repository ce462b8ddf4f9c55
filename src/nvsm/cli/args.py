"""The argparse value types the commands share (torch-free: the parser is built without torch)."""

from __future__ import annotations

import argparse

from nvsm.validate import number_arg

count = number_arg(0, whole=True)  # image counts
positive = number_arg(0, low_open=True)  # scales
nonnegative = number_arg(0)
finite = number_arg()


def whole_number(text: str, low: int) -> int:
    """argparse type: a whole number >= ``low``."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {v}")
    return v


def at_least_1(text: str) -> int:
    """argparse type: a whole number >= 1."""
    return whole_number(text, 1)


def shots(text: str) -> int | None:
    """``--shots``: a whole number, or ``all`` (``None``: every labelled training image)."""
    if text == "all":
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or 'all', got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (or 'all'), got {v}")
    return v


def car_models(text: str) -> tuple[str, ...]:
    """``--car-models``: comma-separated car-model sources (:func:`nvsm.data.car_models.parse_car_models`)."""
    from nvsm.data.car_models import parse_car_models  # numpy: only when the option is given

    try:
        return parse_car_models(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
