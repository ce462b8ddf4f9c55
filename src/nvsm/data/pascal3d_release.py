"""The files of a PASCAL3D+ release, read safely: the CAD models (OFF meshes, and the category cuboid
they give) and the MATLAB annotation records (``Annotations/<cat>_imagenet/<image>.mat``) as plain
Python objects. The conversion into an nvsm dataset is :mod:`nvsm.data.pascal3d`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.format import (
    DatasetError,
    read_text_lines,
)
from nvsm.io import UnsafeFileError, open_regular
from nvsm.mesh import cuboid_dimensions_from_points

VIEWPOINT_FIELDS = ("azimuth", "elevation", "theta", "distance", "focal", "px", "py", "viewport")
"""Viewpoint fields every annotated object must have."""


def load_off(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OFF mesh (PASCAL3D+'s CAD format).

    Accepts the header ``OFF`` on its own line or followed by the counts (``OFF 8 12 0``), ``#``
    comments and blank lines, and polygon faces (triangulated as fans); extra per-face values
    (colours) are ignored.

    Args:
        path: the ``.off`` file.

    Returns:
        ``vertices`` ``(N, 3)`` float64 and ``faces`` ``(M, 3)`` int64 (0-based vertex indices).

    Raises:
        DatasetError: a missing file or a malformed mesh; the message names the file (and line).
    """
    path = Path(path)
    text = read_text_lines(path, "OFF file")
    lines = [(i, ln.split("#", 1)[0].strip()) for i, ln in enumerate(text, 1)]
    lines = [(i, ln) for i, ln in lines if ln]
    if not lines or not lines[0][1].startswith("OFF"):
        raise DatasetError(f"{path}: not an OFF file (the first line must start with 'OFF')")
    head = lines[0][1][3:].split()
    body = lines[1:]
    if not head:
        if not body:
            raise DatasetError(f"{path}: OFF header lacks the vertex/face counts")
        lineno, counts_line = body[0]
        head = counts_line.split()
        body = body[1:]
    else:
        lineno = lines[0][0]
    try:
        nv, nf = int(head[0]), int(head[1])
    except (ValueError, IndexError):
        raise DatasetError(
            f"{path}:{lineno}: expected 'n_vertices n_faces [n_edges]', got {' '.join(head)!r}"
        ) from None
    if nv < 0 or nf < 0:
        raise DatasetError(f"{path}:{lineno}: negative counts {nv} {nf}")
    if len(body) < nv + nf:
        raise DatasetError(
            f"{path}: truncated: header announces {nv} vertices and {nf} faces, file has {len(body)} data lines"
        )
    verts = np.empty((nv, 3), dtype=np.float64)
    for k in range(nv):
        i, ln = body[k]
        parts = ln.split()
        try:
            if len(parts) < 3:
                raise ValueError
            verts[k] = [float(x) for x in parts[:3]]
        except ValueError:
            raise DatasetError(f"{path}:{i}: vertex {k}: expected 3 numbers, got {ln!r}") from None
    if not np.isfinite(verts).all():
        raise DatasetError(f"{path}: vertices contain NaN or inf")
    faces: list[list[int]] = []
    for k in range(nf):
        i, ln = body[nv + k]
        toks = ln.split()
        try:
            n = int(toks[0])
            idx = [int(t) for t in toks[1 : 1 + n]]
        except (ValueError, IndexError):
            raise DatasetError(f"{path}:{i}: face {k}: expected 'n i1 ... in', got {ln!r}") from None
        if n < 3 or len(idx) < n:
            raise DatasetError(f"{path}:{i}: face {k}: expected 'n i1 ... in' with n >= 3, got {ln!r}")
        if min(idx) < 0 or max(idx) >= nv:
            raise DatasetError(f"{path}:{i}: face {k}: vertex index out of range [0, {nv})")
        faces.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1))
    return verts, np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def category_cuboid_ranges(cad_dir: str | Path, coverage: float = 0.99) -> tuple[tuple[float, float], ...]:
    """The cuboid box of a category from its CAD models ``<cad_dir>/NN.off``.

    Only files named by digits (``01.off``, ``02.off``, ...) are read, as in NeMo.

    Raises:
        DatasetError: no CAD folder or no models in it, or a malformed model (naming the file).
    """
    cad_dir = Path(cad_dir)
    if not cad_dir.is_dir():
        raise DatasetError(f"{cad_dir}: CAD folder not found")
    files = sorted(p for p in cad_dir.iterdir() if re.fullmatch(r"\d+\.off", p.name))
    if not files:
        raise DatasetError(f"{cad_dir}: no CAD models (NN.off) found")
    return cuboid_dimensions_from_points([load_off(p)[0] for p in files], coverage)


def _plain(x: Any) -> Any:
    """Turn what ``scipy.io.loadmat`` returns (with any ``squeeze_me``/``struct_as_record``) into
    Python values: structs -> dict, struct arrays and cells -> list, 1-element arrays -> scalar,
    empty arrays -> ``None``, char arrays -> ``str``, numeric arrays -> 1-D float arrays."""
    from scipy.io.matlab import mat_struct

    if isinstance(x, mat_struct):
        return {k: _plain(getattr(x, k)) for k in x._fieldnames}
    if isinstance(x, np.ndarray):
        if x.dtype.names is not None:
            items = [{k: _plain(e[k]) for k in x.dtype.names} for e in x.reshape(-1)]
            return items[0] if len(items) == 1 else items
        if x.size == 0:
            return None
        if x.dtype.kind == "O":
            items = [_plain(e) for e in x.reshape(-1)]
            return items[0] if len(items) == 1 else items
        if x.dtype.kind in "US":
            return "".join(str(e) for e in x.reshape(-1))
        if x.size == 1:
            return x.reshape(-1)[0].item()
        return x.astype(np.float64).reshape(-1)
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, bytes):
        return x.decode()
    return x


@dataclass
class PascalObject:
    """One object of a PASCAL3D+ record (values as stored, except ``index`` which is 0-based).

    ``viewpoint`` is ``None`` for an object without viewpoint annotation, else a dict with at least
    :data:`VIEWPOINT_FIELDS` (degrees for the angles, MATLAB pixel coordinates for ``px, py``).
    """

    index: int
    cls: str
    bbox: tuple[float, float, float, float] | None
    cad_index: int | None
    truncated: bool
    occluded: bool
    difficult: bool
    viewpoint: dict[str, float] | None


@dataclass
class PascalRecord:
    """The parts of a PASCAL3D+ ``record`` the converter uses."""

    path: Path
    width: int
    height: int
    objects: list[PascalObject] = field(default_factory=list)


def _number(v: Any) -> float | None:
    if v is None:
        return None
    try:
        return float(np.asarray(v, dtype=np.float64).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        return None


def _flag(v: Any) -> bool:
    return bool(v) if isinstance(v, (int, float, bool)) else False


def parse_record(raw: Any, path: str | Path = "<record>") -> PascalRecord:
    """Parse the ``record`` variable of a PASCAL3D+ ``.mat`` file, as returned by ``loadmat`` with
    any ``squeeze_me`` / ``struct_as_record`` options.

    Viewpoint fields that are missing or empty become ``None`` (the converter rejects such objects
    only if they are of the category being converted).

    Raises:
        DatasetError: a structural problem (no ``imgsize`` or ``objects``, objects without a
            ``viewpoint`` field, a malformed ``bbox``).
    """
    path = Path(path)
    rec = _plain(raw)
    if isinstance(rec, list) and len(rec) == 1:
        rec = rec[0]
    if not isinstance(rec, dict):
        raise DatasetError(f"{path}: 'record' is not a struct")
    size = rec.get("imgsize")
    if size is None or np.size(size) < 2:
        raise DatasetError(f"{path}: record.imgsize missing or malformed")
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    objs = rec.get("objects")
    if objs is None:
        raise DatasetError(f"{path}: record.objects missing")
    if isinstance(objs, dict):
        objs = [objs]
    out = PascalRecord(path=path, width=int(size[0]), height=int(size[1]))
    for k, o in enumerate(objs):
        if not isinstance(o, dict):
            raise DatasetError(f"{path}: record.objects({k + 1}) is not a struct")
        if "viewpoint" not in o:
            raise DatasetError(f"{path}: record.objects({k + 1}) has no viewpoint field")
        vp = o["viewpoint"]
        if vp is not None:
            if not isinstance(vp, dict):
                raise DatasetError(f"{path}: record.objects({k + 1}).viewpoint is not a struct")
            # a missing or empty field becomes None; _check_viewpoint rejects it for kept objects only
            vp = {f: _number(vp.get(f)) for f in VIEWPOINT_FIELDS}
        bbox = o.get("bbox")
        bbox_t = None
        if bbox is not None:
            b = np.asarray(bbox, dtype=np.float64).reshape(-1)
            if b.size != 4:
                raise DatasetError(f"{path}: record.objects({k + 1}).bbox needs 4 values, got {b.size}")
            bbox_t = tuple(float(v) for v in b)
        cad = _number(o.get("cad_index"))
        out.objects.append(
            PascalObject(
                index=k,
                cls=str(o.get("class") or ""),
                bbox=bbox_t,  # type: ignore[arg-type]
                cad_index=None if cad is None or not math.isfinite(cad) else int(cad),
                truncated=_flag(o.get("truncated")),
                occluded=_flag(o.get("occluded")),
                difficult=_flag(o.get("difficult")),
                viewpoint=vp,
            )
        )
    return out


def read_annotation(path: str | Path) -> PascalRecord:
    """Read and parse a PASCAL3D+ ``.mat`` annotation file.

    Raises:
        DatasetError: a missing, unreadable or malformed file (the message names it).
    """
    import scipy.io

    path = Path(path)
    try:
        with open_regular(path, "annotation") as fh:
            mat = scipy.io.loadmat(fh, squeeze_me=True, struct_as_record=False)
    except FileNotFoundError:
        raise DatasetError(f"{path}: annotation not found") from None
    except UnsafeFileError as exc:
        raise DatasetError(str(exc)) from None
    except Exception as exc:  # scipy raises ValueError, TypeError, MatReadError, ... on bad files
        raise DatasetError(f"{path}: cannot read .mat file ({type(exc).__name__}: {exc})") from exc
    if "record" not in mat:
        raise DatasetError(f"{path}: no 'record' variable")
    return parse_record(mat["record"], path)
