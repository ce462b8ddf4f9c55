"""What a person looks at to trust a dataset: contact sheets of the instances and a dataset card."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from nvsm.data.format import Dataset
from nvsm.data.synth import MeshRenderer, composite


def contact_sheet(
    meshes: Sequence,
    size: tuple[int, int],
    focal: float,
    azimuths_deg: Sequence[float] = (0, 90, 180, 270),
    elevation_deg: float = 15.0,
    names: Sequence[str] | None = None,
) -> Image.Image:
    """One row per instance, one column per azimuth, on white, with the instance name above each row.

    Azimuth 0 must show each object's front, 90 its side (front toward the image's left), 180 its back.
    """
    h, w = size
    r = MeshRenderer(size, supersample=2)
    label = 14
    sheet = Image.new("RGB", (w * len(azimuths_deg), (h + label) * len(meshes) + label), "white")
    draw = ImageDraw.Draw(sheet)
    for j, az in enumerate(azimuths_deg):
        draw.text((j * w + 4, 1), f"azimuth {az:g}, elevation {elevation_deg:g}", fill="black")
    white = np.full((h, w, 3), 255, np.uint8)

    for i, m in enumerate(meshes):
        top = label + i * (h + label)
        draw.text((4, top + 1), names[i] if names else m.spec.name, fill="black")
        for j, az in enumerate(azimuths_deg):
            rgba = r.render(m, (math.radians(az), math.radians(elevation_deg), 0.0, 5.0), focal, (w / 2, h / 2))
            sheet.paste(Image.fromarray(composite(rgba, white)), (j * w, top + label))
            draw.rectangle([j * w, top + label, (j + 1) * w - 1, top + label + h - 1], outline=(200, 200, 200))
    r.ctx.release()
    return sheet


def dataset_card(root: str | Path) -> str:
    """A markdown card: source, settings, and image counts per category, split and occlusion level."""
    ds = Dataset(root)
    meta = ds.meta
    gen = meta.get("generator", {})
    lines = [
        f"Dataset `{Path(root).name}`: source **{meta['source']}**, format v{meta['version']}, created "
        f"{meta['created']}, "
        f"content sha256 `{meta['content_sha256'][:16]}...`."
    ]
    if gen.get("warning"):
        lines.append(f"\n**{gen['warning']}**")
    levels = sorted(
        {lv for c in meta["categories"].values() for s in c["splits"].values() for lv in s["occlusion_levels"]}, key=int
    )
    # label kinds (format version 2): shown when any split holds records without a full pose
    kinds = any(set(s.get("labels", {})) - {"pose"} for c in meta["categories"].values() for s in c["splits"].values())
    head = (
        "| category | split | instances | images | "
        + " | ".join(f"L{lv}" for lv in levels)
        + " |"
        + (" labels |" if kinds else "")
    )
    lines += ["", head, "|" + "---|" * (4 + len(levels) + kinds)]
    for cat, c in sorted(meta["categories"].items()):
        for split, s in sorted(c["splits"].items()):
            labels = ", ".join(f"{k} {v}" for k, v in sorted(s.get("labels", {"pose": s["images"]}).items()))
            lines.append(
                f"| {cat} | {split} | {s['instances']} | {s['images']} | "
                + " | ".join(str(s["occlusion_levels"].get(lv, 0)) for lv in levels)
                + " |"
                + (f" {labels} |" if kinds else "")
            )
    cfg = gen.get("config")
    if cfg:
        lines.append("")
        lines.append(
            f"Crops {', '.join(f'{k} {v[0]}x{v[1]}' for k, v in gen.get('camera', {}).get('crop', {}).items())} "
            "(HxW), focal "
            f"{gen.get('camera', {}).get('focal')}, distance 5 (+-{cfg['distance_jitter']:.0%}), seed {cfg['seed']}, "
            f"scale {cfg['scale']}; built in {gen.get('build_seconds')} s."
        )
    if gen.get("asset_packages"):
        lines.append(
            "Debian packages: " + ", ".join(f"{k} {v}" for k, v in sorted(gen["asset_packages"].items())) + "."
        )
    if gen.get("models"):
        lines += ["", "| category | model | split | faces | source | licence |", "|---|---|---|---|---|---|"]
        for cat, models in sorted(gen["models"].items()):
            split_of = {n: s for s, names in gen.get("instances", {}).get(cat, {}).items() for n in names}
            for m in models:
                lines.append(
                    f"| {cat} | {m['name']} | {split_of.get(m['name'], '-')} | {m['faces']} | {m['package']} "
                    f"| {m['licence']} |"
                )
        lines.append("")
    if gen.get("cuboid_ranges"):
        lines.append(
            "Cuboids (99% of the instances' vertices): "
            + "; ".join(
                f"{c} " + " x ".join(f"[{lo:.2f}, {hi:.2f}]" for lo, hi in r)
                for c, r in sorted(gen["cuboid_ranges"].items())
            )
            + "."
        )
    return "\n".join(lines) + "\n"
