"""Schema checks of what nvsm reads back: dataset records, ``dataset.json``, a run's ``config.json``,
``checkpoint.pt`` and ``model.pt``, and the numbers a training step leaves.

Every check raises :class:`SchemaError` (a ``ValueError``) with one message naming the file, the
record or line, and the field: ``"<file>:<line>: principal must be 2 finite numbers, got 5"``. The
readers call these where they read (:class:`nvsm.data.format.Dataset`, :class:`nvsm.run.RunDir`,
:meth:`nvsm.model.PoseModel.load`), so a damaged or hostile file stops the command with exit 2 before
any of its values is used.

Version tolerance: a ``model.pt`` written by another nvsm version may hold model settings this one
does not know (a newer nvsm): they are left out with a warning and the model is built from the rest;
if its weights then do not fit, the file is refused with "made by nvsm X.Y, this is A.B". A setting
it lacks that has a default (an older nvsm) takes the default. This module imports nothing of nvsm
but :mod:`nvsm.version`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from typing import Any

from nvsm.version import __version__

log = logging.getLogger(__name__)

__all__ = [
    "SchemaError",
    "TrainingDivergedError",
    "check_checkpoint",
    "check_cuboid_ranges",
    "check_dataset_meta",
    "check_finite_loss",
    "check_finite_state",
    "check_model_config",
    "check_record_fields",
    "check_run_config",
    "made_by",
]


class SchemaError(ValueError):
    """A file whose content does not follow its schema (the message names file, line and field)."""


class TrainingDivergedError(ValueError):
    """A training step whose loss or weights are not finite: the run stops, its last good checkpoint kept."""


def made_by(version: Any) -> str:
    """``"made by nvsm X.Y, this is A.B"`` (``"made by another nvsm version"`` when unknown)."""
    if not isinstance(version, str) or not version:
        return f"made by another nvsm version, this is {__version__}"
    return f"made by nvsm {version}, this is {__version__}"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(where: str, name: str, v: Any, n: int) -> None:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(_is_number(x) for x in v):
        raise SchemaError(f"{where}: {name} must be {n} finite numbers, got {v!r}")


def _whole(where: str, name: str, v: Any, low: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise SchemaError(f"{where}: {name} must be a whole number >= {low}, got {v!r}")


def _string(where: str, name: str, v: Any, optional: bool = False) -> None:
    if not (isinstance(v, str) or (optional and v is None)):
        raise SchemaError(f"{where}: {name} must be a string{' or null' if optional else ''}, got {v!r}")


def check_record_fields(d: Mapping[str, Any], where: str) -> None:
    """The crop fields of a dataset record (types, shapes, finite numbers, ranges); the label rules
    are :meth:`nvsm.data.format.Annotation.validate`'s.

    Raises:
        SchemaError: naming ``where`` (file and line) and the field.
    """
    d = {"label": "pose", "occlusion_level": 0, "extra": {}, **d}  # the fields' defaults
    for k in ("id", "image", "category", "instance", "source", "label"):
        _string(where, k, d.get(k))
    for k in ("mask", "viewpoint"):
        _string(where, k, d.get(k), optional=True)
    _numbers(where, "principal", d.get("principal"), 2)
    _numbers(where, "bbox", d.get("bbox"), 4)
    _whole(where, "height", d.get("height"), 1)
    _whole(where, "width", d.get("width"), 1)
    _whole(where, "occlusion_level", d.get("occlusion_level"), 0)
    occ = d.get("occlusion")
    if occ is not None and not (_is_number(occ) and 0 <= occ <= 1):
        raise SchemaError(f"{where}: occlusion must be null or a number in [0, 1], got {occ!r}")
    if not isinstance(d.get("extra"), dict):
        raise SchemaError(f"{where}: extra must be a JSON object, got {d.get('extra')!r}")


def check_cuboid_ranges(ranges: Any, where: str) -> tuple[tuple[float, float], ...]:
    """``((x0, x1), (y0, y1), (z0, z1))``: three pairs of finite numbers with ``low < high``.

    Raises:
        SchemaError: naming ``where`` and what is wrong.
    """
    if not isinstance(ranges, (list, tuple)) or len(ranges) != 3:
        raise SchemaError(f"{where}: cuboid_ranges must be 3 [low, high] pairs (x, y, z), got {ranges!r}")
    for axis, r in zip("xyz", ranges):
        _numbers(where, f"cuboid_ranges {axis}", r, 2)
        if not r[0] < r[1]:
            raise SchemaError(f"{where}: cuboid_ranges {axis}: low must be below high, got {list(r)}")
    return tuple((float(a), float(b)) for a, b in ranges)


def check_dataset_meta(meta: Any, where: str) -> None:
    """``dataset.json`` beyond its format and version: the split counts and the generator's cuboids.

    Raises:
        SchemaError: naming the file and the field.
    """
    cats = meta.get("categories", {})
    for cat, v in cats.items():
        for sp, info in v.get("splits", {}).items():
            if not isinstance(info, dict):
                raise SchemaError(f"{where}: categories.{cat}.splits.{sp} must be a JSON object, got {info!r}")
    gen = meta.get("generator", {})
    if not isinstance(gen, dict):
        raise SchemaError(f"{where}: generator must be a JSON object, got {type(gen).__name__}")
    cub = gen.get("cuboid_ranges", {})
    if not isinstance(cub, dict):
        raise SchemaError(f"{where}: generator.cuboid_ranges must map categories to ranges, got {cub!r}")
    for cat, r in cub.items():
        check_cuboid_ranges(r, f"{where}: generator.cuboid_ranges.{cat}")


_MODEL_FIELDS: dict[str, str] = {
    "category": "string",
    "cuboid_ranges": "cuboid",
    "crop_size": "size",
    "focal": "positive",
    "backbone": "string",
    "dim": "count",
    "n_vertices": "count",
    "momentum": "fraction",
    "clutter_size": "count",
    "feature_source": "string",
    "imagenet_strides": "counts",
}


def check_model_config(d: Any, where: str, known: Iterable[str], required: Iterable[str], version: Any) -> dict:
    """A ``model.pt``'s ``model_config`` checked field by field; the fields this nvsm does not know
    (a newer nvsm's) are left out with a warning.

    Args:
        d: the stored ``model_config``.
        where: the file, for messages.
        known: the fields of :class:`nvsm.model.ModelConfig`.
        required: those without a default.
        version: the file's ``nvsm_version``.

    Returns:
        The known fields (a missing one with a default is left to the default).

    Raises:
        SchemaError: not a mapping, a required field missing (with :func:`made_by`), or a wrong value.
    """
    if not isinstance(d, dict):
        raise SchemaError(f"{where}: model_config must be a mapping, got {type(d).__name__}")
    known = set(known)
    unknown = sorted(set(d) - known)
    if unknown:
        log.warning("%s: model settings %s are unknown here (%s); left out", where, unknown, made_by(version))
    missing = sorted(set(required) - set(d))
    if missing:
        raise SchemaError(f"{where}: model_config lacks {missing} ({made_by(version)}); retrain with this nvsm")
    out = {k: v for k, v in d.items() if k in known}
    for k, v in out.items():
        kind, f = _MODEL_FIELDS.get(k), f"model_config.{k}"
        if kind == "string":
            _string(where, f, v)
        elif kind == "cuboid":
            check_cuboid_ranges(v, f"{where}: {f}")
        elif kind == "size":
            if not isinstance(v, (list, tuple)) or len(v) != 2:
                raise SchemaError(f"{where}: {f} must be [height, width], got {v!r}")
            for x in v:
                _whole(where, f, x, 1)
        elif kind == "positive" and not (_is_number(v) and v > 0):
            raise SchemaError(f"{where}: {f} must be a positive finite number, got {v!r}")
        elif kind == "count":
            _whole(where, f, v, 1)
        elif kind == "fraction" and not (_is_number(v) and 0 <= v <= 1):
            raise SchemaError(f"{where}: {f} must be a number in [0, 1], got {v!r}")
        elif kind == "counts":
            if not isinstance(v, (list, tuple)) or not v:
                raise SchemaError(f"{where}: {f} must be a list of whole numbers, got {v!r}")
            for x in v:
                _whole(where, f, x, 1)
    return out


def check_run_config(cfg: Any, where: str, parts: Iterable[str], known: Mapping[str, Iterable[str]]) -> dict:
    """A run's ``config.json`` before a resume compares it: a JSON object whose ``parts`` are objects.

    A setting of a compared part that this nvsm does not know (``known[part]``; a newer nvsm wrote the
    file) would change what the run learns, so it is refused with :func:`made_by`; other unknown
    top-level entries are informational and ignored.

    Raises:
        SchemaError: naming the file and the part or setting.
    """
    if not isinstance(cfg, dict):
        raise SchemaError(f"{where}: a run configuration must be a JSON object, got {type(cfg).__name__}")
    for part in parts:
        sec = cfg.get(part, {})
        if not isinstance(sec, dict):
            raise SchemaError(f"{where}: section {part!r} must be a JSON object, got {type(sec).__name__} {sec!r}")
        if part in known:
            extra = sorted(set(sec) - set(known[part]))
            if extra:
                raise SchemaError(
                    f"{where}: {part} settings {extra} are unknown here ({made_by(cfg.get('nvsm_version'))}); "
                    "resume it with that nvsm, or use another --out"
                )
    return cfg


def check_checkpoint(ck: dict[str, Any], where: str, unit: str) -> None:
    """A run checkpoint's entries (schema :data:`nvsm.run.CHECKPOINT_KEYS`) and generator states.

    Raises:
        SchemaError: naming the file and the entry.
    """
    import torch

    _whole(where, "done", ck.get("done"), 0)
    secs = ck.get("seconds")
    if not (_is_number(secs) and secs >= 0):
        raise SchemaError(f"{where}: seconds must be a finite number >= 0, got {secs!r}")
    if ck.get("unit") != unit:
        raise SchemaError(f"{where}: unit is {ck.get('unit')!r}, this kind of run counts {unit!r}s; use another --out")
    state = ck.get("state")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SchemaError(f"{where}: state must map names to tensors")
    if not isinstance(ck.get("optimizer"), dict):
        raise SchemaError(f"{where}: optimizer must be a mapping, got {type(ck.get('optimizer')).__name__}")
    for k in ("torch_rng", "background_rng"):
        v = ck.get(k)
        if (k in ck or k == "torch_rng") and not (isinstance(v, torch.Tensor) and v.dtype == torch.uint8):
            raise SchemaError(f"{where}: {k} must be a torch generator state (a uint8 tensor), got {type(v).__name__}")
    flip = ck.get("flip_rng")
    if "flip_rng" in ck and not (isinstance(flip, dict) and isinstance(flip.get("bit_generator"), str)):
        raise SchemaError(f"{where}: flip_rng must be a numpy generator state (a mapping), got {type(flip).__name__}")


def check_finite_loss(stats: Mapping[str, float], where: str) -> None:
    """Stop a run whose training step gave a non-finite loss.

    Raises:
        TrainingDivergedError: naming ``where`` and what to change.
    """
    loss = stats.get("loss")
    if loss is not None and not math.isfinite(loss):
        raise TrainingDivergedError(
            f"{where}: the training loss became {loss}; the run stopped (its last checkpoint is kept): "
            "lower --lr or --weight-decay and train again"
        )


def check_finite_state(state: Mapping[str, Any], where: str) -> None:
    """Refuse to save weights that are not finite (after a step that overflowed).

    Raises:
        TrainingDivergedError: naming the first such tensor and what to change.
    """
    import torch

    for name, t in state.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise TrainingDivergedError(
                f"{where}: the weights became non-finite ({name}); the run stopped and its last good "
                "checkpoint is kept: lower --lr or --weight-decay and train again"
            )


def number_arg(low: float | None = None, *, low_open: bool = False, whole: bool = False):
    """An argparse ``type`` for a finite number (a whole one with ``whole``) of at least ``low``
    (above it with ``low_open``): ``nan``, ``inf`` and numbers out of range are refused by argparse
    with the flag named, before any work (``argument --scale: must be > 0, got 0.0``)."""
    import argparse

    def parse(text: str) -> float | int:
        try:
            v = int(text) if whole else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'a whole' if whole else 'a'} number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (v < low or (low_open and v == low)):
            raise argparse.ArgumentTypeError(f"must be {'>' if low_open else '>='} {low}, got {v}")
        return v

    return parse
