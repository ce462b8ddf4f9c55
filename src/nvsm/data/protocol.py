"""Few-shot protocol datasets: a few labelled images of one dataset, optionally beside another
dataset's labels, the rest as the unlabelled pool, and a held-out test split (paper section 4,
the KITTI protocol: 7, 20 or 50 labelled cars, the rest of the training cars unlabelled).

:func:`protocol_dataset` writes one dataset folder (:mod:`nvsm.data.format`) per few-shot budget::

    <out>/<category>/train   the few-shot labelled records of <data>'s train split
                             (nvsm.data.splits.fewshot_split with shots and seed), then every record
                             of each --extra-labelled dataset's <category>/train
    <out>/<category>/pool    the rest of <data>'s train split (their labels are kept only so that
                             NVSM can report its pseudo-labels' accuracy; no training uses them),
                             then the records of each --extra-unlabelled DATA[:SPLIT]
    <out>/<category>/test    <data>'s test split, held out (never labelled, never in the pool)
    <out>/fewshot/<category>_train_shots<N>_seed<S>.json   the split file of the labelled ids

Train NeMo on it with ``--shots all`` (every record of ``train``), NVSM with ``--shots all
--unlabelled <out> --unlabelled-split pool``, and evaluate on ``test``. Every source must have the
same crop (size and focal, i.e. crop scale) as ``<data>``, and record ids must be unique across the
sources; both are checked before anything is written. Images are re-written losslessly (PNG). The
dataset's cuboid (``generator.cuboid_ranges``, which training reads) is the first source's that has
one (``<data>``, then the extra labelled ones in order; rendered data carry their models' extent).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from PIL import Image
from tqdm import tqdm

from nvsm.data.format import Annotation, Dataset, DatasetError, DatasetWriter, Split
from nvsm.data.splits import fewshot_split, save_split

log = logging.getLogger(__name__)

POOL_SPLIT = "pool"
"""The split of a protocol dataset that holds the unlabelled pool."""


def parse_source(text: str, default_split: str) -> tuple[str, str]:
    """``DATA`` or ``DATA:SPLIT`` -> ``(DATA, SPLIT)`` (``default_split`` when no split is named)."""
    data, sep, split = str(text).rpartition(":")
    if not sep or not split or "/" in split:
        return str(text), default_split
    return data, split


def _source_split(data: str | Path, category: str, split: str, what: str) -> Split:
    """``data``'s ``category/split``, or a :class:`DatasetError` naming ``what`` (the option)."""
    try:
        ds = Dataset(data)
    except DatasetError as exc:
        raise DatasetError(f"{what}: {exc}") from None
    if category not in ds.categories:
        raise DatasetError(f"{what}: {data} has no category {category!r} (it has {ds.categories})")
    if split not in ds.splits(category):
        raise DatasetError(f"{what}: {data} has no split {category}/{split} (it has {ds.splits(category)})")
    return ds.split(category, split)


def check_same_crops(ref: Split, other: Split, what: str) -> None:
    """Refuse ``other`` unless all its records have ``ref``'s crop size and focal (crop scale).

    Raises:
        DatasetError: naming both annotation files, both crops and the fix.
    """
    r0 = ref.records[0]
    for r in other.records:
        if (r.height, r.width) != (r0.height, r0.width) or abs(r.focal - r0.focal) > 1e-6 * r0.focal:
            raise DatasetError(
                f"{what}: {other.root / 'annotations.jsonl'} record {r.id!r} is a {r.height}x{r.width} crop with "
                f"focal {r.focal:g}, but {ref.root / 'annotations.jsonl'} has {r0.height}x{r0.width} crops with "
                f"focal {r0.focal:g}: convert both at the same --scale (crop scale {r0.focal / 3000:g})"
            )


def _copy(
    writer: DatasetWriter, split: Split, recs: list[Annotation], out_split: str, label: str | None, progress: bool
) -> None:
    """Write ``recs`` of ``split`` into ``out_split`` (``label="none"``: as unlabelled records)."""
    for r in tqdm(recs, desc=f"{out_split} <- {split.root}", unit="image", disable=not progress):
        rec = dataclasses.replace(r, extra=dict(r.extra), mask=None)
        if label == "none":  # an unlabelled pool record: no angles, by the format's rules
            rec = dataclasses.replace(rec, label="none", azimuth=None, elevation=None, theta=None, viewpoint=None)
        mp = split.mask_path(r)
        mask = Image.open(mp).convert("L") if mp is not None else None
        writer.add(rec, split.load_image(r), split=out_split, mask=mask)


def _new_pool_records(
    sp: Split, what: str, train: Split, test: Split, data: str | Path
) -> tuple[Split, list[Annotation]]:
    """The records of an extra pool source that are not already ``train``'s (the same id: the same
    car of another conversion of the same frames, e.g. ``nvsm data kitti`` with looser filters).

    Raises:
        DatasetError: a record that is a held-out test record, or (KITTI conversions) that comes
            from one of ``data``'s test frames.
    """
    test_ids = {r.id for r in test.records}
    test_frames = set(Dataset(data).meta.get("generator", {}).get("frames", {}).get(test.name, []))
    have = {r.id for r in train.records}
    out = []
    for r in sp.records:
        frame = r.extra.get("label", {}).get("frame") if isinstance(r.extra.get("label"), dict) else None
        if r.id in test_ids or (frame is not None and frame in test_frames):
            raise DatasetError(
                f"--extra-unlabelled {what}: record {r.id!r} is a held-out car of {test.root} (or of its frames): "
                "convert the extra pool with the same --seed and frame split, and pass its train split"
            )
        if r.id not in have:
            out.append(r)
    if len(out) < len(sp.records):
        log.info(
            "%s: %d of its %d records are already in %s (left out)",
            what,
            len(sp.records) - len(out),
            len(sp.records),
            train.root,
        )
    return sp, out


def _check_unique_ids(sources: list[tuple[Split, list[Annotation]]]) -> None:
    """Refuse record ids that repeat across the protocol dataset's sources (each a split and the
    records taken from it).

    Raises:
        DatasetError: naming the id and the two splits that hold it.
    """
    seen: dict[str, Path] = {}
    for sp, recs in sources:
        for r in recs:
            if r.id in seen:
                raise DatasetError(
                    f"record id {r.id!r} is in both {seen[r.id]} and {sp.root}: the sources of a protocol dataset "
                    "need unique ids"
                )
            seen[r.id] = sp.root


def _first_cuboid(datasets: list[str | Path], category: str) -> Any:
    """The model's cuboid: the ``cuboid_ranges`` of the first dataset that names one for ``category``
    (``nvsm.train.model_config_for`` reads it), or ``None``."""
    for p in datasets:
        ranges = Dataset(p).meta.get("generator", {}).get("cuboid_ranges", {}).get(category)
        if ranges is not None:
            return ranges
    return None


def _copy_sources(
    w: DatasetWriter,
    train: Split,
    test: Split,
    labelled_ids: set[str],
    extras: list[Split],
    pools: list[tuple[Split, list[Annotation]]],
    progress: bool,
) -> None:
    """Copy every source's records into the protocol dataset's splits: the labelled cars and the
    extra labelled poses into ``train``, the other cars and the extra pools (unlabelled) into the pool,
    the held-out cars into ``test``."""
    _copy(w, train, [r for r in train.records if r.id in labelled_ids], "train", None, progress)
    for sp in extras:
        _copy(w, sp, [r for r in sp.records if r.label == "pose"], "train", None, progress)
    _copy(w, train, [r for r in train.records if r.id not in labelled_ids], POOL_SPLIT, None, progress)
    for sp, recs in pools:
        _copy(w, sp, recs, POOL_SPLIT, "none", progress)
    _copy(w, test, list(test.records), "test", None, progress)


def protocol_dataset(
    data: str | Path,
    out: str | Path,
    category: str,
    shots: int,
    seed: int = 0,
    extra_labelled: list[str | Path] | tuple = (),
    extra_unlabelled: list[str] | tuple = (),
    test_split: str = "test",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a few-shot protocol dataset (see the module docstring); returns ``out``.

    Args:
        data: the dataset whose ``<category>/train`` gives the labelled and unlabelled records and
            whose ``<category>/<test_split>`` is held out (e.g. ``nvsm data kitti``'s cars).
        shots: labelled records of ``data``'s train split (:func:`nvsm.data.splits.fewshot_split`:
            spread over pose space up to 7, random above).
        extra_labelled: datasets whose ``<category>/train`` records all join the labelled split
            (e.g. rendered labels from ``nvsm data synth``).
        extra_unlabelled: ``DATA`` or ``DATA:SPLIT`` (default split ``train``) whose records join the
            pool as unlabelled (label ``none``: their labels, if any, are dropped); records whose id
            is already in ``data``'s train split are left out (the same car), and a held-out car
            (an id of the test split, or a KITTI record from one of its frames) is refused.

    Raises:
        DatasetError: a missing dataset, category or split, a crop scale unlike ``data``'s, record
            ids that repeat across the sources, or a ``shots`` the train split cannot give.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    train = _source_split(data, category, "train", "--data")
    test = _source_split(data, category, test_split, "--test-split")
    try:
        info = fewshot_split(train, shots, seed)
    except ValueError as exc:
        raise DatasetError(f"--shots: {exc}") from None
    labelled_ids = set(info["ids"])
    extras = [(_source_split(p, category, "train", "--extra-labelled"), p) for p in extra_labelled]
    pools = []
    for text in extra_unlabelled:
        p, sp = parse_source(str(text), "train")
        pools.append((_source_split(p, category, sp, "--extra-unlabelled"), f"{p}:{sp}"))
    for sp, what in [(test, "--test-split")] + [(s, f"--extra-labelled {p}") for s, p in extras]:
        check_same_crops(train, sp, what)
    for sp, what in pools:
        check_same_crops(train, sp, f"--extra-unlabelled {what}")
    pools = [(_new_pool_records(sp, what, train, test, data), what) for sp, what in pools]
    _check_unique_ids([(s_, s_.records) for s_ in [train, test] + [s for s, _ in extras]] + [sr for sr, _ in pools])
    DatasetWriter.check_target(out, overwrite)
    generator: dict[str, Any] = {
        "converter": "nvsm.data.protocol.protocol_dataset",
        "data": str(data),
        "category": category,
        "shots": int(shots),
        "seed": int(seed),
        "method": info["method"],
        "labelled_ids": info["ids"],
        "extra_labelled": [str(p) for _, p in extras],
        "extra_unlabelled": [w for _, w in pools],
        "test_split": test_split,
    }
    ranges = _first_cuboid([data, *[p for _, p in extras]], category)
    if ranges is not None:
        generator["cuboid_ranges"] = {category: ranges}
    src = Dataset(data).meta.get("source", "kitti")
    with DatasetWriter(out, source=src, generator=generator, overwrite=overwrite, image_format="png") as w:
        _copy_sources(w, train, test, labelled_ids, [s for s, _ in extras], [sr for sr, _ in pools], progress)
    save_split(out, info)
    log.info(
        "protocol dataset %s: %d labelled of %d (+%d extra labelled), pool %d, test %d",
        out,
        len(labelled_ids),
        len(train.records),
        sum(len(s.records) for s, _ in extras),
        len(train.records) - len(labelled_ids) + sum(len(r) for (_, r), _ in pools),
        len(test.records),
    )
    return Path(out)
