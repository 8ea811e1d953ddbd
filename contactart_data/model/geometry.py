"""Pose recovery in torch: 6D rotations, the closed-form Umeyama fit, RANSAC-Umeyama, the NOCS-gated rotation and
posed boxes.

Conventions (docs/conventions.md): a part pose maps part NOCS n to camera points p = s R n + T; box corner i
is `centre + extents / 2 * BOX_CORNER_SIGNS[i]`. Shapes are in the docstrings: B batch, N points, P slots,
H RANSAC hypotheses.
"""

from __future__ import annotations

import torch

from contactart_data.conventions.nocs import BOX_CORNER_SIGNS
from contactart_data.model.metrics import rotation_error_deg

_EPS = 1e-8


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt of Zhou et al. 2019; the 6D vector is (R[:, 0], R[:, 1])."""
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns, the order of `rot6d_to_matrix` and the loaders."""
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def scale_translation(points: torch.Tensor, nocs: torch.Tensor, weights: torch.Tensor,
                      rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares s, T of p = s R n + T with R given (Umeyama with the rotation fixed).

    points (B, N, 3), nocs (B, P, N, 3) or (B, N, 3), weights (B, P, N) >= 0, rot (B, P, 3, 3) ->
    s (B, P), T (B, P, 3). With means p_bar, n_bar under the weights:
    s = sum w (p - p_bar) . R (n - n_bar) / sum w |n - n_bar|^2 and T = p_bar - s R n_bar.
    Differentiable in every input; a part with (near) zero weight gets s = 0 and T = p_bar.
    """
    if nocs.dim() == 3:
        nocs = nocs.unsqueeze(1).expand(-1, weights.shape[1], -1, -1)
    w = weights / weights.sum(-1, keepdim=True).clamp_min(_EPS)               # (B, P, N)
    p_bar = torch.einsum("bpn,bnc->bpc", w, points)                          # (B, P, 3)
    n_bar = torch.einsum("bpn,bpnc->bpc", w, nocs)
    dp = points.unsqueeze(1) - p_bar.unsqueeze(2)                            # (B, P, N, 3)
    dn = nocs - n_bar.unsqueeze(2)
    r_dn = torch.einsum("bpij,bpnj->bpni", rot, dn)
    num = (w * (dp * r_dn).sum(-1)).sum(-1)
    den = (w * (dn * dn).sum(-1)).sum(-1)
    s = num / den.clamp_min(_EPS)
    t = p_bar - s.unsqueeze(-1) * torch.einsum("bpij,bpj->bpi", rot, n_bar)
    return s, t


def robust_scale_translation(points: torch.Tensor, nocs: torch.Tensor, weights: torch.Tensor,
                             rot: torch.Tensor, iters: int = 2, cut: float = 3.0
                             ) -> tuple[torch.Tensor, torch.Tensor]:
    """`scale_translation`, refitted `iters` times without the points whose residual |s R n + T - p| exceeds
    `cut` times the part's weighted median residual (stereo flying pixels at silhouettes carry the clean NOCS of
    their pixel but lie centimetres off the surface). Same shapes."""
    if nocs.dim() == 3:
        nocs = nocs.unsqueeze(1).expand(-1, weights.shape[1], -1, -1)
    s, t = scale_translation(points, nocs, weights, rot)
    for _ in range(iters):
        pred = s[..., None, None] * torch.einsum("bpij,bpnj->bpni", rot, nocs) + t.unsqueeze(2)
        res = (pred - points.unsqueeze(1)).norm(dim=-1)                         # (B, P, N)
        s, t = scale_translation(points, nocs, _trimmed(weights, res, cut), rot)
    return s, t


def gated_nocs_rotation(points: torch.Tensor, nocs: torch.Tensor, weights: torch.Tensor, rot: torch.Tensor,
                        gate_deg: float, iters: int = 0, cut: float = 3.0) -> torch.Tensor:
    """points (B, N, 3), nocs (B, P, N, 3), weights (B, P, N), rot (B, P, 3, 3) -> (B, P, 3, 3): the weighted
    Umeyama rotation of each part's predicted NOCS onto the points where it is within `gate_deg` of `rot` (and
    the part has >= 8 points' weight), else `rot` (the head's rotation as a gate against the NOCS fit's flips).
    `iters` refits drop the points whose residual exceeds `cut` times the part's weighted median, as
    `robust_scale_translation` does. On the CPU (the gate's angle is `metrics.rotation_error_deg`)."""
    src = nocs.double()
    dst = points.double().unsqueeze(1).expand(-1, nocs.shape[1], -1, -1)
    w0 = weights.double()
    r_fit, s_fit, t_fit = umeyama(src, dst, w0)
    for _ in range(iters):
        pred = s_fit[..., None, None] * torch.einsum("bpij,bpnj->bpni", r_fit, src) + t_fit.unsqueeze(2)
        r_fit, s_fit, t_fit = umeyama(src, dst, _trimmed(w0, (pred - dst).norm(dim=-1), cut))
    angle = torch.from_numpy(rotation_error_deg(r_fit.detach().numpy(), rot.detach().double().numpy()))
    keep = (angle <= gate_deg) & (weights.sum(-1) >= 8.0)
    return torch.where(keep[..., None, None], r_fit.to(rot), rot)


def _trimmed(weights: torch.Tensor, res: torch.Tensor, cut: float) -> torch.Tensor:
    """weights (..., N) without the points whose residual res (..., N) exceeds `cut` times the weighted median
    (with 0.1 mm of slack); the residuals carry no gradient."""
    med = _weighted_median(res.detach(), weights.detach())
    return weights * (res.detach() <= cut * med.unsqueeze(-1) + 1e-4).to(weights.dtype)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Median of x (..., N) under weights w (..., N) -> (...)."""
    xs, order = x.sort(dim=-1)
    ws = w.gather(-1, order)
    c = ws.cumsum(-1)
    half = 0.5 * c[..., -1:]
    k = (c < half).sum(-1, keepdim=True).clamp(max=x.shape[-1] - 1)
    return xs.gather(-1, k).squeeze(-1)


def umeyama(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Similarity (R, s, T) with dst ~ s R src + T, least squares (Umeyama 1991), batched.

    src, dst (..., N, 3), weights (..., N) or None -> R (..., 3, 3), s (...), T (..., 3).
    """
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    w = weights / weights.sum(-1, keepdim=True).clamp_min(_EPS)
    mu_s = (w.unsqueeze(-1) * src).sum(-2)
    mu_d = (w.unsqueeze(-1) * dst).sum(-2)
    xs, xd = src - mu_s.unsqueeze(-2), dst - mu_d.unsqueeze(-2)
    cov = torch.einsum("...n,...ni,...nj->...ij", w, xd, xs)
    u, sig, vh = torch.linalg.svd(cov)
    d = torch.ones_like(sig)
    d[..., 2] = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d[..., 2] = torch.where(d[..., 2] == 0, torch.ones_like(d[..., 2]), d[..., 2])
    rot = u @ torch.diag_embed(d) @ vh
    var_s = (w * (xs * xs).sum(-1)).sum(-1)
    s = (sig * d).sum(-1) / var_s.clamp_min(_EPS)
    t = mu_d - s.unsqueeze(-1) * torch.einsum("...ij,...j->...i", rot, mu_s)
    return rot, s, t


def ransac_umeyama(nocs: torch.Tensor, points: torch.Tensor, hypotheses: int = 128, threshold: float = 0.02,
                   generator: torch.Generator | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """RANSAC over 4-point Umeyama fits from NOCS (M, 3) to points (M, 3), then a refit on the inliers.

    An inlier lies within `threshold` metres of its transformed NOCS. Returns R (3, 3), s (), T (3,) and the
    inlier mask (M,). With fewer than 4 points, the plain fit of what there is (identity if none).
    """
    m = nocs.shape[0]
    if m < 4:
        if m == 0:
            return (torch.eye(3, dtype=points.dtype), points.new_zeros(()), points.new_zeros(3),
                    torch.zeros(0, dtype=torch.bool))
        r, s, t = umeyama(nocs, points)
        return r, s, t, torch.ones(m, dtype=torch.bool)
    idx = torch.randint(0, m, (hypotheses, 4), generator=generator)
    r, s, t = umeyama(nocs[idx], points[idx])                                # (H, 3, 3), (H,), (H, 3)
    pred = s[:, None, None] * torch.einsum("hij,nj->hni", r, nocs) + t[:, None]
    inl = (pred - points[None]).norm(dim=-1) < threshold                      # (H, M)
    best = int(inl.sum(-1).argmax())
    mask = inl[best]
    if int(mask.sum()) < 4:
        mask = torch.ones(m, dtype=torch.bool)
    r, s, t = umeyama(nocs[mask], points[mask])
    return r, s, t, mask


def posed_boxes(nocs_box: torch.Tensor, rot: torch.Tensor, scale: torch.Tensor, trans: torch.Tensor
                ) -> torch.Tensor:
    """Corners s R c + T of NOCS boxes: nocs_box (..., 8, 3), rot (..., 3, 3), scale (...), trans (..., 3)."""
    return scale[..., None, None] * torch.einsum("...ij,...kj->...ki", rot, nocs_box) + trans.unsqueeze(-2)


def box_from_extents(extents: torch.Tensor, center: torch.Tensor | float = 0.5) -> torch.Tensor:
    """The 8 corners (..., 8, 3) of axis-aligned boxes of `extents` (..., 3) about `center`, in corner order."""
    signs = torch.as_tensor(BOX_CORNER_SIGNS, dtype=extents.dtype, device=extents.device)
    center = torch.as_tensor(center, dtype=extents.dtype, device=extents.device)
    if center.dim() > 0:
        center = center.unsqueeze(-2)
    return center + 0.5 * extents.unsqueeze(-2) * signs


def ransac_scale_translation(points: torch.Tensor, nocs: torch.Tensor, weights: torch.Tensor, rot: torch.Tensor,
                             hypotheses: int = 32, threshold: float = 0.01,
                             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """s, T of p = s R n + T with R given, by RANSAC: each hypothesis fits s and T to 2 points drawn by weight;
    the one whose points within `threshold` (m) carry the most weight wins, and `scale_translation` refits on
    those points. Shapes as `scale_translation`; not differentiable in the choice of inliers (evaluation)."""
    if nocs.dim() == 3:
        nocs = nocs.unsqueeze(1).expand(-1, weights.shape[1], -1, -1)
    b, p, n = weights.shape
    w = weights.detach().reshape(b * p, n).clamp_min(0) + 1e-12
    pick = torch.multinomial(w, 2 * hypotheses, replacement=True, generator=generator).reshape(b, p, hypotheses, 2)
    rn = torch.einsum("bpij,bpnj->bpni", rot, nocs)                           # (B, P, N, 3)
    pts = points.unsqueeze(1).expand(-1, p, -1, -1)
    g = lambda x, i: torch.gather(x, 2, i.unsqueeze(-1).expand(-1, -1, -1, 3))  # noqa: E731
    r1, r2 = g(rn, pick[..., 0]), g(rn, pick[..., 1])                         # (B, P, H, 3)
    p1, p2 = g(pts, pick[..., 0]), g(pts, pick[..., 1])
    dr = r1 - r2
    s_h = ((p1 - p2) * dr).sum(-1) / (dr * dr).sum(-1).clamp_min(_EPS)         # |R dn| = |dn|
    t_h = 0.5 * (p1 + p2 - s_h.unsqueeze(-1) * (r1 + r2))
    res = (s_h[..., None, None] * rn.unsqueeze(2) + t_h.unsqueeze(3) - pts.unsqueeze(2)).norm(dim=-1)
    inl = res < threshold                                                      # (B, P, H, N)
    score = (inl * weights.detach().unsqueeze(2)).sum(-1)
    score = torch.where((s_h > 0) & ((dr * dr).sum(-1) > 1e-8), score, torch.full_like(score, -1.0))
    best = score.argmax(-1)                                                    # (B, P)
    mask = torch.gather(inl, 2, best[..., None, None].expand(-1, -1, 1, n)).squeeze(2)
    enough = (mask * (weights > 0)).sum(-1, keepdim=True) >= 3
    w_fit = torch.where(enough, weights * mask, weights)
    return scale_translation(points, nocs, w_fit, rot)
