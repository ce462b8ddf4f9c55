"""Speed and agreement of the feature rasteriser backends, printed as one JSON object.

    python benchmarks/raster.py [--poses 144] [--sizes 32 64] [--repeat 5] [--out FILE]

For each backend (``torch``, ``gl``) in the same process: forward and forward+backward seconds for
a batch of poses rendering a ~1000-vertex car cuboid with D = 128 features at each square size; the
rasterisation step alone (visible face per pixel, the only part that differs between backends); one
pose at a time (the latency that matters for per-image pose refinement); and the agreement of the two
backends (coverage mismatch, face mismatch, maximum feature difference where the faces agree).
For context it also times a brute-force PyTorch rasteriser (every face against every pixel).

Times are medians over ``--repeat`` runs after one warm-up, on whatever machine runs it (see
``machine`` in the output); compare backends as ratios within one run.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import platform
import statistics
import sys
import time

import torch

from nvsm.geometry import Camera, make_poses, project_points
from nvsm.io import json_text
from nvsm.mesh import category_cuboid
from nvsm.render import get_rasterizer, gl_available, render_features


def brute_force_face_index(uv, depth, faces, image_size, chunk=2):
    """Every face against every pixel centre (vectorised per chunk of poses)."""
    h, w = image_size
    b = uv.shape[0]
    rows, cols = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    p = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)  # (HW, 2)
    out = []
    for s in range(0, b, chunk):
        q = uv[s : s + chunk][:, faces]  # (c, F, 3, 2)
        iz = (1.0 / depth[s : s + chunk])[:, faces]  # (c, F, 3)
        x, y = q[..., 0, None], q[..., 1, None]  # (c, F, 3, 1)
        dx1, dy1 = x[:, :, 1] - x[:, :, 0], y[:, :, 1] - y[:, :, 0]
        dx2, dy2 = x[:, :, 2] - x[:, :, 0], y[:, :, 2] - y[:, :, 0]
        area = dx1 * dy2 - dx2 * dy1
        px, py = p[:, 0], p[:, 1]
        l0 = ((x[:, :, 1] - px) * (y[:, :, 2] - py) - (y[:, :, 1] - py) * (x[:, :, 2] - px)) / area
        l1 = ((x[:, :, 2] - px) * (y[:, :, 0] - py) - (y[:, :, 2] - py) * (x[:, :, 0] - px)) / area
        l2 = 1 - l0 - l1
        inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        inv = l0 * iz[..., 0:1] + l1 * iz[..., 1:2] + l2 * iz[..., 2:3]
        inv = torch.where(inside, inv, torch.full_like(inv, -1.0))
        best, idx = inv.max(dim=1)  # (c, HW)
        out.append(torch.where(best > 0, idx, torch.full_like(idx, -1)).reshape(-1, h, w))
    return torch.cat(out)


def timed(fn, repeat) -> tuple[float, float]:
    """``(median, minimum)`` seconds over ``repeat`` runs after a warm-up."""
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts)


def time_backend(rast, mesh, feats, poses, cam, target, repeat) -> tuple[dict, object]:
    """Times of one backend at one size (medians, and minima under ``min_s``) and its no-grad output."""

    def fwd():
        p = poses.clone().requires_grad_(True)
        f = feats.clone().requires_grad_(True)
        return render_features(mesh.vertices, mesh.faces, f, p, cam, backend=rast), p, f

    def fwd_bwd():
        out, _, _ = fwd()
        (out.features * target).sum().backward()

    def fwd_nograd():
        with torch.no_grad():
            return render_features(mesh.vertices, mesh.faces, feats, poses, cam, backend=rast)

    uv, depth = project_points(mesh.vertices, poses, cam)
    one = poses[:1]

    def one_pose():
        f = feats.clone().requires_grad_(True)
        p = one.clone().requires_grad_(True)
        render_features(mesh.vertices, mesh.faces, f, p, cam, backend=rast).features.sum().backward()

    runs = {
        "forward_s": fwd,
        "forward_nograd_s": fwd_nograd,
        "forward_backward_s": fwd_bwd,
        "rasterise_only_s": lambda: rast.face_index(uv, depth, mesh.faces, cam.image_size),
        "single_pose_forward_backward_s": one_pose,
    }
    times = {k: timed(fn, repeat) for k, fn in runs.items()}
    rec: dict = {k: v[0] for k, v in times.items()}
    rec["min_s"] = {k: v[1] for k, v in times.items()}
    out = fwd_nograd()
    rec["coverage"] = float(out.mask.float().mean())
    return rec, out


def machine_info() -> dict:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=144)
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-brute-force", action="store_true")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--markdown", default=None, help="also write a markdown table of the results here")
    args = ap.parse_args(argv)

    torch.manual_seed(0)
    mesh = category_cuboid("car", n_vertices=1000)
    backends = ["torch"] + (["gl"] if gl_available() else [])
    result: dict = {
        "benchmark": "raster",
        "machine": machine_info(),
        "mesh": {"category": "car", "vertices": mesh.n_vertices, "faces": mesh.n_faces},
        "poses": args.poses,
        "dim": args.dim,
        "repeat": args.repeat,
        "gl_renderer": get_rasterizer("gl").renderer if "gl" in backends else None,
        "sizes": {},
    }
    g = torch.Generator().manual_seed(0)
    poses = make_poses(
        torch.rand(args.poses, generator=g) * 2 * math.pi,
        torch.rand(args.poses, generator=g) * math.radians(50) - math.radians(10),
        torch.rand(args.poses, generator=g) * math.radians(20) - math.radians(10),
        5.0,
    )
    feats = torch.nn.functional.normalize(torch.randn(mesh.n_vertices, args.dim), dim=1)
    for s in args.sizes:
        cam = Camera(3.75 * s, (s, s))  # the car spans about 75% of the width
        target = torch.randn(args.poses, s, s, args.dim)
        rec: dict = {}
        outs = {}
        for name in backends:
            rec[name], outs[name] = time_backend(get_rasterizer(name), mesh, feats, poses, cam, target, args.repeat)
        if not args.no_brute_force:
            uv, depth = project_points(mesh.vertices, poses, cam)
            brute = functools.partial(brute_force_face_index, uv, depth, mesh.faces, cam.image_size)
            rec["torch_bruteforce"] = {"rasterise_only_s": timed(brute, 1)[0]}
        if "gl" in outs:
            a, b = outs["torch"], outs["gl"]
            same = a.face_idx == b.face_idx
            rec["agreement"] = {
                "coverage_mismatch_fraction": float((a.mask != b.mask).float().mean()),
                "face_mismatch_fraction": float((~same).float().mean()),
                "max_feature_diff_where_faces_agree": float((a.features - b.features).abs()[same].max()),
                "max_feature_diff_all_pixels": float((a.features - b.features).abs().max()),
            }
            rec["speedup_gl_over_torch"] = {
                k: rec["torch"][k] / rec["gl"][k]
                for k in ("forward_s", "forward_backward_s", "rasterise_only_s", "single_pose_forward_backward_s")
            }
            if "torch_bruteforce" in rec:
                rec["speedup_gl_over_torch"]["rasterise_only_vs_bruteforce"] = (
                    rec["torch_bruteforce"]["rasterise_only_s"] / rec["gl"]["rasterise_only_s"]
                )
        result["sizes"][f"{s}x{s}"] = rec

    # rasterisation at a full car crop (vertex visibility for training labels, data rendering)
    crop = Camera.canonical((256, 672))
    uv, depth = project_points(mesh.vertices, poses, crop)
    rec = {}
    for name in backends:
        face_index = functools.partial(get_rasterizer(name).face_index, uv, depth, mesh.faces, crop.image_size)
        med, mn = timed(face_index, max(1, args.repeat // 2))
        rec[name] = {"rasterise_only_s": med, "min_s": mn}
    if "gl" in rec:
        rec["speedup_gl_over_torch"] = rec["torch"]["rasterise_only_s"] / rec["gl"]["rasterise_only_s"]
    result["sizes"]["crop_256x672_rasterise_only"] = rec
    text = json_text(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write(to_markdown(result))
    return result


def to_markdown(r: dict) -> str:
    """The table of docs/rasteriser.md: medians in seconds, speed-ups as torch / gl within the run."""
    m = r["machine"]
    lines = [
        f"{r['poses']} poses, car cuboid of {r['mesh']['vertices']} vertices / {r['mesh']['faces']} faces, "
        f"D = {r['dim']}, median of {r['repeat']} runs; {m['cpu']}, {m['torch_threads']} threads, torch {m['torch']}, "
        f"gl = {r['gl_renderer']}.",
        "",
        "| size | backend | forward (s) | forward+backward (s) | rasterise only (s) | 1 pose fwd+bwd (s) |",
        "|---|---|---|---|---|---|",
    ]
    for size, rec in r["sizes"].items():
        if size.startswith("crop"):
            continue
        for b in ("torch", "gl"):
            if b in rec:
                x = rec[b]
                lines.append(
                    f"| {size} | {b} | {x['forward_s']:.3f} | {x['forward_backward_s']:.3f} | "
                    f"{x['rasterise_only_s']:.3f} | {x['single_pose_forward_backward_s']:.4f} |"
                )
        if "torch_bruteforce" in rec:
            brute_s = rec["torch_bruteforce"]["rasterise_only_s"]
            lines.append(f"| {size} | brute-force torch (context) | | | {brute_s:.2f} | |")
    lines.append("")
    crop = r["sizes"].get("crop_256x672_rasterise_only")
    if crop and "gl" in crop:
        lines.append(
            f"Rasterising at the full 256x672 car crop (vertex visibility, data rendering), {r['poses']} poses: "
            f"torch {crop['torch']['rasterise_only_s']:.2f} s, gl {crop['gl']['rasterise_only_s']:.2f} s "
            f"({crop['speedup_gl_over_torch']:.1f}x)."
        )
    for size, rec in r["sizes"].items():
        if "agreement" in rec:
            a = rec["agreement"]
            sp = rec["speedup_gl_over_torch"]
            lines.append(
                f"{size}: coverage mismatch {a['coverage_mismatch_fraction']:.2%}, face mismatch "
                f"{a['face_mismatch_fraction']:.2%}, max feature difference where faces agree "
                f"{a['max_feature_diff_where_faces_agree']:.1e}; gl speed-up forward+backward "
                f"{sp['forward_backward_s']:.2f}x, rasterise only {sp['rasterise_only_s']:.2f}x "
                f"({sp.get('rasterise_only_vs_bruteforce', float('nan')):.0f}x over brute force)."
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
