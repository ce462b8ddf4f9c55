"""The reference rasteriser: pure PyTorch, any device (CPU, CUDA).

For every triangle of every pose, the pixel centres inside its screen bounding box are enumerated
(vectorised, in chunks of bounded memory); each candidate is tested with edge functions, its inverse
depth is interpolated linearly in screen space, and a z-buffer keeps, per pixel, the candidate with
the largest inverse depth (ties: the lowest face index, as OpenGL's draw order gives). Cost grows with
the number of covered pixel candidates, not with faces x pixels.
"""

from __future__ import annotations

import torch

from nvsm.render.base import check_mesh_inputs


class TorchRasterizer:
    """Pure-PyTorch z-buffer rasteriser (see the module docstring).

    Args:
        max_candidates: upper bound on pixel candidates processed at once (memory control).
    """

    name = "torch"

    def __init__(self, max_candidates: int = 1 << 22) -> None:
        self.max_candidates = int(max_candidates)

    @torch.no_grad()
    def face_index(
        self, uv: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, image_size: tuple[int, int]
    ) -> torch.Tensor:
        b, v, f = check_mesh_inputs(uv, depth, faces)
        h, w = int(image_size[0]), int(image_size[1])
        dev = uv.device
        uv = uv.detach()
        faces = faces.long()
        tri = uv[:, faces]  # (B, F, 3, 2)
        inv = (1.0 / depth.detach())[:, faces]  # (B, F, 3)
        x = tri[..., 0].reshape(-1, 3)
        y = tri[..., 1].reshape(-1, 3)
        iz = inv.reshape(-1, 3)
        # pixel columns c with centre c + 0.5 inside [min x, max x]
        c0 = torch.ceil(x.min(1).values - 0.5).clamp(min=0)
        c1 = torch.floor(x.max(1).values - 0.5).clamp(max=w - 1)
        r0 = torch.ceil(y.min(1).values - 0.5).clamp(min=0)
        r1 = torch.floor(y.max(1).values - 0.5).clamp(max=h - 1)
        area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
        wb = (c1 - c0 + 1).clamp(min=0)
        hb = (r1 - r0 + 1).clamp(min=0)
        n = (wb * hb).long()
        keep = torch.nonzero((n > 0) & (area.abs() > 1e-12)).squeeze(1)
        if keep.numel() == 0:
            return torch.full((b, h, w), -1, dtype=torch.long, device=dev)
        order = keep[torch.argsort(n[keep])]
        n_sorted = n[order]

        keys, invs, fids = [], [], []
        start = 0
        total = order.numel()
        while start < total:
            # grow the chunk while (count x largest candidate count) stays within budget
            kmax = int(n_sorted[min(total - 1, start)].item())
            length = max(1, self.max_candidates // max(kmax, 1))
            stop = min(total, start + length)
            kmax = int(n_sorted[stop - 1].item())
            while stop - start > 1 and (stop - start) * kmax > self.max_candidates:
                stop = start + max(1, (stop - start) // 2)
                kmax = int(n_sorted[stop - 1].item())
            t = order[start:stop]
            start = stop
            k = torch.arange(kmax, device=dev)
            nt = n[t][:, None]
            wt = wb[t].long()[:, None]
            valid = k[None, :] < nt
            kx = k[None, :] % wt
            ky = torch.div(k[None, :], wt, rounding_mode="floor")
            px = c0[t][:, None] + kx + 0.5
            py = r0[t][:, None] + ky + 0.5
            xt, yt, at = x[t], y[t], area[t][:, None]
            l0 = ((xt[:, 1:2] - px) * (yt[:, 2:3] - py) - (yt[:, 1:2] - py) * (xt[:, 2:3] - px)) / at
            l1 = ((xt[:, 2:3] - px) * (yt[:, 0:1] - py) - (yt[:, 2:3] - py) * (xt[:, 0:1] - px)) / at
            l2 = 1.0 - l0 - l1
            inside = valid & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            if not inside.any():
                continue
            izt = iz[t]
            ipix = l0 * izt[:, 0:1] + l1 * izt[:, 1:2] + l2 * izt[:, 2:3]
            bidx = torch.div(t, f, rounding_mode="floor")[:, None].expand_as(px)
            key = bidx * (h * w) + (py - 0.5).long() * w + (px - 0.5).long()
            keys.append(key[inside])
            invs.append(ipix[inside])
            fids.append((t % f)[:, None].expand_as(px)[inside])
        out = torch.full((b * h * w,), -1, dtype=torch.long, device=dev)
        if not keys:
            return out.reshape(b, h, w)
        key = torch.cat(keys)
        ipix = torch.cat(invs)
        fid = torch.cat(fids)
        zbuf = torch.full((b * h * w,), -float("inf"), dtype=ipix.dtype, device=dev)
        zbuf.scatter_reduce_(0, key, ipix, reduce="amax")
        win = ipix >= zbuf[key]
        big = torch.iinfo(torch.long).max
        best = torch.full((b * h * w,), big, dtype=torch.long, device=dev)
        best.scatter_reduce_(0, key[win], fid[win], reduce="amin")
        out = torch.where(best == big, out, best)
        return out.reshape(b, h, w)
