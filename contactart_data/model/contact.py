"""The contact prior of the paper's Sec 4.3: a DDPM over the per-point contact map, and its two baselines.

The contact map of a cloud of N points is x0 in {-1, 1}^N (the loaders' `contact`, mapped by 2c - 1). Only x is
noised; the per-point PointNet++ feature z (B, N, C) of the estimator's backbone is the condition, so L_diff
trains the backbone too (the paper's "end-to-end fashion", Eq 8).

    alpha_bar_t = prod_{s<=t} (1 - beta_s)                                  (noise schedule, t = 1..T)
    x_t         = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps,  eps ~ N(0, I)     (q(x_t | x0), closed form)
    L_diff      = |eps - eps_theta(z, x_t, t)|^2                            (paper Eq 7, mean over valid points)
    x0_hat      = (x_t - sqrt(1 - alpha_bar_t) eps_theta) / sqrt(alpha_bar_t)
    DDPM step   : x_{t-1} ~ N(mu(x_t, x0_hat), sigma_t^2),  sigma_t^2 = beta_t (1 - a_{t-1}) / (1 - a_t)
    DDIM step   : x_{t'} = sqrt(a_{t'}) x0_hat + sqrt(1 - a_{t'}) eps_theta          (eta = 0, deterministic)

Sampling draws K maps from independent noise and averages them (SegDiff's "multiple generations"); a point is in
contact when the mean exceeds `threshold`. Heads (`contact.head`):

- `diffusion`: eps_theta is a per-point MLP over concat(z, x_t, time embedding) (the paper's Eq 7);
- `affine`: the paper's Affine baseline, the MLP's layers replaced by FFJORD's ConcatSquash layers
  `(W h + b) * sigmoid(W_g e + b_g) + W_b e` over h = concat(z, x_t) with context e = the time embedding;
- `regression`: the paper's Regression baseline, an MLP from z to a contact logit, trained with BCE.

Shapes: B batch, N points, C feature channels, K samples.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from contactart_data.model.config import ContactConfig

TRAINED_HEADS = ("diffusion", "affine", "regression")     # contact.head besides "none"


def noise_schedule(steps: int, kind: str = "cosine", beta_start: float = 1e-4, beta_end: float = 0.02
                   ) -> torch.Tensor:
    """betas (T,) float64 of t = 1..T. `linear`: Ho et al. 2020's linear betas; `cosine`: Nichol & Dhariwal
    2021's alpha_bar(t) = cos^2(((t/T + s)/(1 + s)) pi/2) with s = 0.008, betas clipped at 0.999."""
    if kind == "linear":
        return torch.linspace(beta_start, beta_end, steps, dtype=torch.float64)
    if kind == "cosine":
        s = 0.008
        t = torch.arange(steps + 1, dtype=torch.float64) / steps
        f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
        abar = f / f[0]
        return (1 - abar[1:] / abar[:-1]).clamp(max=0.999)
    raise ValueError(f"unknown noise schedule {kind!r} (linear, cosine)")


def alphas_cumprod(betas: torch.Tensor) -> torch.Tensor:
    """alpha_bar (T,) = cumulative product of 1 - beta."""
    return torch.cumprod(1.0 - betas, 0)


def q_sample(x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, abar: torch.Tensor) -> torch.Tensor:
    """x_t (B, N) from x0 (B, N), 0-based step indices t (B,) and noise (B, N): the closed form of q(x_t | x0)."""
    a = abar.to(x0)[t][:, None]
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) 0-based step indices -> (B, dim) sinusoidal embedding (Ho et al. 2020, after Vaswani et al.):
    sin and cos of t * 10000^(-i / (dim/2 - 1)), i = 0 .. dim/2 - 1."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device)
                      / max(half - 1, 1))
    ang = t.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class NoiseMLP(nn.Module):
    """eps_theta: per point, concat(z (C), x_t (1), time embedding (E)) -> hidden ... -> 1 (paper Eq 7)."""

    def __init__(self, c_feat: int, hidden: int, layers: int, time_dim: int):
        super().__init__()
        dims = [c_feat + 1 + time_dim] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            mods += [nn.Conv1d(a, b, 1), nn.SiLU()]
        mods.append(nn.Conv1d(dims[-1], 1, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, z: torch.Tensor, x_t: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """z (B, N, C), x_t (B, N), emb (B, E) -> eps (B, N)."""
        n = z.shape[1]
        h = torch.cat([z, x_t[..., None], emb[:, None].expand(-1, n, -1)], dim=-1)
        return self.net(h.transpose(1, 2))[:, 0]


class ConcatSquash(nn.Module):
    """FFJORD's ConcatSquashLinear, per point: (W h + b) * sigmoid(W_g e + b_g) + W_b e."""

    def __init__(self, c_in: int, c_out: int, c_ctx: int):
        super().__init__()
        self.layer = nn.Conv1d(c_in, c_out, 1)
        self.gate = nn.Linear(c_ctx, c_out)
        self.bias = nn.Linear(c_ctx, c_out, bias=False)

    def forward(self, h: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """h (B, C_in, N), ctx (B, C_ctx) -> (B, C_out, N)."""
        return self.layer(h) * torch.sigmoid(self.gate(ctx))[..., None] + self.bias(ctx)[..., None]


class SquashNoiseNet(nn.Module):
    """The Affine baseline's eps_theta: ConcatSquash layers over concat(z, x_t), the time embedding as context."""

    def __init__(self, c_feat: int, hidden: int, layers: int, time_dim: int):
        super().__init__()
        dims = [c_feat + 1] + [hidden] * layers + [1]
        self.layers = nn.ModuleList(ConcatSquash(a, b, time_dim) for a, b in zip(dims[:-1], dims[1:], strict=True))

    def forward(self, z: torch.Tensor, x_t: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = torch.cat([z, x_t[..., None]], dim=-1).transpose(1, 2)
        for i, layer in enumerate(self.layers):
            h = layer(h, emb)
            if i < len(self.layers) - 1:
                h = nn.functional.silu(h)
        return h[:, 0]


class ContactHead(nn.Module):
    """The contact prior on per-point features z (B, N, C): `loss` for training, `sample` for the map."""

    def __init__(self, c_feat: int, config: ContactConfig):
        super().__init__()
        self.config = config
        self.head = config.head
        if config.head == "regression":
            dims = [c_feat] + [config.hidden] * config.layers
            mods: list[nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:], strict=True):
                mods += [nn.Conv1d(a, b, 1), nn.SiLU()]
            mods.append(nn.Conv1d(dims[-1], 1, 1))
            self.net: nn.Module = nn.Sequential(*mods)
        elif config.head in ("diffusion", "affine"):
            cls = NoiseMLP if config.head == "diffusion" else SquashNoiseNet
            self.net = cls(c_feat, config.hidden, config.layers, config.time_dim)
            betas = noise_schedule(config.steps, config.schedule, config.beta_start, config.beta_end)
            self.register_buffer("betas", betas.float(), persistent=False)
            self.register_buffer("abar", alphas_cumprod(betas).float(), persistent=False)
        else:
            raise ValueError(f"unknown contact head {config.head!r} ({', '.join(TRAINED_HEADS)})")

    def eps(self, z: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """eps_theta(z, x_t, t): z (B, N, C), x_t (B, N), t (B,) 0-based -> (B, N)."""
        return self.net(z, x_t, time_embedding(t, self.config.time_dim))

    def loss(self, z: torch.Tensor, contact: torch.Tensor, valid: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """L_diff (Eq 7) or, for `regression`, BCE; means over the valid points. contact (B, N) bool, valid
        (B, N) bool (the first n_valid points of each cloud; the rest repeat them). A contact point weighs
        `contact.pos_weight`, any other valid point 1."""
        w = valid.float()
        if self.config.pos_weight != 1:
            w = w * (1 + (self.config.pos_weight - 1) * contact.float())
        if self.head == "regression":
            logit = self.net(z.transpose(1, 2))[:, 0]
            bce = nn.functional.binary_cross_entropy_with_logits(logit, contact.float(), reduction="none")
            return (bce * w).sum() / w.sum().clamp_min(1)
        b = z.shape[0]
        x0 = contact.float() * 2 - 1
        t = torch.randint(0, self.config.steps, (b,), generator=generator).to(z.device)
        noise = torch.randn(x0.shape, generator=generator).to(z)
        x_t = q_sample(x0, t, noise, self.abar)
        err = (self.eps(z, x_t, t) - noise) ** 2
        return (err * w).sum() / w.sum().clamp_min(1)

    @torch.no_grad()
    def sample(self, z: torch.Tensor, generator: torch.Generator | None = None,
               samples: int | None = None) -> torch.Tensor:
        """The mean contact map (B, N) in [0, 1]: for the diffusion heads, the mean over K = `samples` (default
        `contact.samples`) generations of (x0 + 1) / 2 by `contact.sampler`; for regression, the sigmoid."""
        if self.head == "regression":
            return torch.sigmoid(self.net(z.transpose(1, 2))[:, 0])
        k = samples or self.config.samples
        b, n = z.shape[:2]
        zk = z.repeat_interleave(k, 0)                                        # (B K, N, C)
        x = torch.randn((b * k, n), generator=generator).to(z)
        abar = self.abar.to(z)
        if self.config.sampler == "ddim":
            seq = torch.linspace(self.config.steps - 1, 0, self.config.sample_steps).round().long().unique_consecutive()
        else:
            seq = torch.arange(self.config.steps - 1, -1, -1)
        for i, t in enumerate(seq.tolist()):
            tt = torch.full((b * k,), t, dtype=torch.long, device=z.device)
            eps = self.eps(zk, x, tt)
            a_t = abar[t]
            x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-1, 1)
            if self.config.sampler == "ddim":
                if i + 1 == len(seq):
                    x = x0
                    break
                a_next = abar[int(seq[i + 1])]
                eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()            # consistent with the clamped x0
                x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
            else:
                if t == 0:
                    x = x0
                    break
                a_prev, beta = abar[t - 1], self.betas[t].to(z)
                mean = (a_prev.sqrt() * beta / (1 - a_t)) * x0 + ((1 - beta).sqrt() * (1 - a_prev) / (1 - a_t)) * x
                var = beta * (1 - a_prev) / (1 - a_t)
                x = mean + var.sqrt() * torch.randn(x.shape, generator=generator).to(z)
        return ((x.reshape(b, k, n) + 1) / 2).mean(1)

    def contacts(self, z: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, N) bool: the predicted contact map, the mean map above `contact.threshold`."""
        return self.sample(z, generator) > self.config.threshold


def contact_scores(pred: torch.Tensor, true: torch.Tensor, valid: torch.Tensor | None = None) -> dict[str, float]:
    """Per-point precision, recall, F1 and IoU (in %) of predicted vs true contact maps (bool, any shape),
    counted over all points together (micro average). Where a denominator is 0: 100 when nothing is predicted
    and nothing is true, else 0 (no prediction at all has precision 0, not 100)."""
    if valid is not None:
        pred, true = pred & valid, true & valid
    tp = int((pred & true).sum())
    fp = int((pred & ~true).sum())
    fn = int((~pred & true).sum())

    agree = tp + fp + fn == 0                      # nothing predicted and nothing true

    def ratio(a: int, b: int) -> float:
        return 100.0 * a / b if b else (100.0 if agree else 0.0)

    p, r = ratio(tp, tp + fp), ratio(tp, tp + fn)
    f1 = ratio(2 * tp, 2 * tp + fp + fn)
    return {"precision": p, "recall": r, "F1": f1, "IoU": ratio(tp, tp + fp + fn), "true_points": tp + fn,
            "pred_points": tp + fp}


def contact_placement(pred: torch.Tensor, true: torch.Tensor, points: torch.Tensor, part: torch.Tensor,
                      near: float = 0.02) -> dict[str, float | None]:
    """Where the predicted contact points lie, against the true ones (issue 16's "contacts predicted on the wrong
    part"). pred, true (B, N) bool (already restricted to valid points), points (B, N, 3) m, part (B, N) int (the
    true slot of each point). Returns shares in %, None where there is nothing to share:

    - in_contact_frames: of the predicted points, those in frames that have a true contact point;
    - on_contact_part: of those, the ones on a part (slot) that holds a true contact point in their frame;
    - near: of those, the ones within `near` m of a true contact point of their frame;
    - median_mm: their median distance to the nearest true contact point of their frame (mm);
    - frames_without_prediction: of the frames with true contacts, those with no predicted point."""
    has_true = true.any(-1)                                              # (B,)
    n_pred = int(pred.sum())
    in_frames = pred & has_true[:, None]
    n_in = int(in_frames.sum())
    on_part = near_n = 0
    dists: list[torch.Tensor] = []
    for i in torch.nonzero(in_frames.any(-1))[:, 0].tolist():
        p, q = points[i][in_frames[i]], points[i][true[i]]
        parts = torch.unique(part[i][true[i]])
        on_part += int(torch.isin(part[i][in_frames[i]], parts).sum())
        d = torch.cdist(p.double(), q.double()).min(-1).values
        near_n += int((d <= near).sum())
        dists.append(d)

    def share(a: int, b: int) -> float | None:
        return 100.0 * a / b if b else None

    n_frames = int(has_true.sum())
    return {"in_contact_frames": share(n_in, n_pred), "on_contact_part": share(on_part, n_in),
            "near": share(near_n, n_in),
            "median_mm": float(torch.cat(dists).median()) * 1000 if dists else None,
            "frames_without_prediction": share(int((has_true & ~pred.any(-1)).sum()), n_frames)}


__all__ = ["TRAINED_HEADS", "ContactHead", "alphas_cumprod", "contact_placement", "contact_scores", "noise_schedule",
           "q_sample", "time_embedding"]
