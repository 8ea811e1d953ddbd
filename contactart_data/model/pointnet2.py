"""PointNet++ (Qi et al. 2017) in plain torch: farthest-point sampling, ball query, set abstraction and
feature propagation. No custom ops, so it runs wherever torch does (CPU here; CUDA when present).

Shapes: B batch, N input points, S sampled centres, K neighbours, C channels.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def farthest_point_sample(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """Indices (B, n) of n points of xyz (B, N, 3) chosen by farthest-point sampling, starting at point 0.

    Deterministic (no random start), so a seed is not needed and a batch gives the same centres everywhere.
    """
    b, num, _ = xyz.shape
    idx = torch.zeros(b, n, dtype=torch.long, device=xyz.device)
    dist = torch.full((b, num), float("inf"), dtype=xyz.dtype, device=xyz.device)
    far = torch.zeros(b, dtype=torch.long, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(n):
        idx[:, i] = far
        d = ((xyz - xyz[rows, far].unsqueeze(1)) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        far = dist.argmax(-1)
    return idx


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C) at idx (B, ...) -> (B, ..., C)."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Indices (B, S, k) of up to k points of xyz (B, N, 3) within `radius` of each centre (B, S, 3), the
    first k in point order; short groups repeat their first member (the centre itself is always in)."""
    d2 = torch.cdist(centres, xyz).pow(2)                                  # (B, S, N)
    num = xyz.shape[1]
    order = torch.arange(num, device=xyz.device).expand_as(d2)
    masked = torch.where(d2 <= radius * radius, order, torch.full_like(order, num))
    idx = masked.topk(min(k, num), dim=-1, largest=False).values          # the k smallest indices, sorted
    first = idx[..., :1].expand_as(idx)
    idx = torch.where(idx == num, first, idx)
    if idx.shape[-1] < k:
        idx = torch.cat([idx, idx[..., :1].expand(*idx.shape[:-1], k - idx.shape[-1])], dim=-1)
    return idx


def _mlp(channels: Sequence[int], dim: int = 2) -> nn.Sequential:
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dim == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
        layers += [conv(c_in, c_out, 1, bias=False), norm(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """Sample `npoint` centres (all points as one group when npoint is None), group neighbours within
    `radius`, run a shared MLP on (relative xyz, features) and max-pool each group."""

    def __init__(self, npoint: int | None, radius: float, nsample: int, in_channels: int, mlp: Sequence[int]):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = _mlp([in_channels + 3, *mlp])

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), feats (B, N, C) or None -> centres (B, S, 3), features (B, S, C')."""
        if self.npoint is None:
            centres = xyz.new_zeros(xyz.shape[0], 1, 3)
            grouped = xyz.unsqueeze(1)                                      # (B, 1, N, 3)
            g_feats = feats.unsqueeze(1) if feats is not None else None
        else:
            centres = gather(xyz, farthest_point_sample(xyz, self.npoint))
            idx = ball_query(xyz, centres, self.radius, self.nsample)
            grouped = gather(xyz, idx) - centres.unsqueeze(2)              # (B, S, K, 3)
            g_feats = gather(feats, idx) if feats is not None else None
        x = grouped if g_feats is None else torch.cat([grouped, g_feats], dim=-1)
        x = self.mlp(x.permute(0, 3, 1, 2))                                 # (B, C', S, K)
        return centres, x.max(dim=-1).values.transpose(1, 2)


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto fine points (inverse-distance weights of the 3 nearest), concatenate
    the fine points' own features and run a shared MLP."""

    def __init__(self, in_channels: int, mlp: Sequence[int]):
        super().__init__()
        self.mlp = _mlp([in_channels, *mlp], dim=1)

    def forward(self, xyz_fine: torch.Tensor, xyz_coarse: torch.Tensor, feats_fine: torch.Tensor | None,
                feats_coarse: torch.Tensor) -> torch.Tensor:
        """(B, N, 3), (B, S, 3), (B, N, C1) or None, (B, S, C2) -> (B, N, C')."""
        if xyz_coarse.shape[1] == 1:
            interp = feats_coarse.expand(-1, xyz_fine.shape[1], -1)
        else:
            d, idx = torch.cdist(xyz_fine, xyz_coarse).topk(3, dim=-1, largest=False)
            w = 1.0 / (d * d + 1e-8)
            w = w / w.sum(-1, keepdim=True)
            interp = (gather(feats_coarse, idx) * w.unsqueeze(-1)).sum(2)
        x = interp if feats_fine is None else torch.cat([feats_fine, interp], dim=-1)
        return self.mlp(x.transpose(1, 2)).transpose(1, 2)


class PointNet2(nn.Module):
    """SSG PointNet++ for per-point outputs: set abstractions down to one global feature, feature propagation
    back to every input point. `layers` lists (npoint, radius m, nsample, mlp) per abstraction, the last with
    npoint None (group all); `fp` lists the propagation MLPs from the coarsest up."""

    def __init__(self, layers: Sequence[tuple[int | None, float, int, Sequence[int]]],
                 fp: Sequence[Sequence[int]]):
        super().__init__()
        if len(fp) != len(layers):
            raise ValueError(f"need one feature-propagation MLP per set abstraction ({len(layers)}), got {len(fp)}")
        self.sa = nn.ModuleList()
        c, widths = 0, [0]
        for npoint, radius, nsample, mlp in layers:
            self.sa.append(SetAbstraction(npoint, radius, nsample, c, mlp))
            c = mlp[-1]
            widths.append(c)
        self.global_channels = c
        self.fp = nn.ModuleList()
        c_up = c
        for i, mlp in enumerate(fp):
            skip = widths[len(layers) - 1 - i]
            self.fp.append(FeaturePropagation(c_up + skip, mlp))
            c_up = mlp[-1]
        self.point_channels = c_up

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) -> per-point features (B, N, C_point), global feature (B, C_global)."""
        xyzs, feats = [xyz], [None]
        for sa in self.sa:
            x, f = sa(xyzs[-1], feats[-1])
            xyzs.append(x)
            feats.append(f)
        up = feats[-1]
        for i, fp in enumerate(self.fp):
            j = len(self.sa) - 1 - i
            up = fp(xyzs[j], xyzs[j + 1], feats[j], up)
        return up, feats[-1][:, 0]
