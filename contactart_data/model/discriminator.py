"""The articulation prior of the paper's Sec 4.2: a discriminator D over the part boxes of one frame, with the
least-squares GAN losses of Eq 2 and 3.

D sees the P x 8 x 3 corners of a frame's part boxes and a mask of the slots it may look at. The paper gives
no architecture and no frame; ours:

- **frame** (`adv.frame`): `camera` (the corners as they are, metres) or `object` (centred on the mean of the
  masked parts' centres and divided by their RMS corner distance from it: the layout without the object's
  place and size);
- **architecture** (`adv.spectral_norm`: each linear layer spectrally normalised): a shared MLP embeds each
  slot's 24 coordinates together with a one-hot slot id; a masked max and a masked mean over the slots feed an
  MLP to one score. Masked-out slots (absent, unseen) never enter the pooling, so D cannot tell real from fake
  by zeros in them.

Shapes: B frames, P slots.
"""

from __future__ import annotations

import torch
from torch import nn

FRAMES = ("camera", "object")


def normalise_boxes(boxes: torch.Tensor, mask: torch.Tensor, frame: str) -> torch.Tensor:
    """boxes (B, P, 8, 3), mask (B, P) bool -> boxes in `frame` (same shape)."""
    if frame == "camera":
        return boxes
    if frame != "object":
        raise ValueError(f"unknown frame {frame!r}; use one of {', '.join(FRAMES)}")
    w = mask.to(boxes.dtype)[..., None, None]                                 # (B, P, 1, 1)
    n = w.sum(1).clamp_min(1.0)                                               # (B, 1, 1)
    centre = (boxes.mean(2, keepdim=True) * w).sum(1, keepdim=True) / n[:, None]   # (B, 1, 1, 3)
    d2 = ((boxes - centre) ** 2).sum(-1, keepdim=True) * w                    # (B, P, 8, 1)
    rms = (d2.sum((1, 2), keepdim=True) / (8.0 * n[:, None])).sqrt().clamp_min(1e-6)
    return (boxes - centre) / rms


class BoxDiscriminator(nn.Module):
    """D(boxes (B, P, 8, 3), mask (B, P)) -> scores (B,): 1 for boxes that look like simulated ground truth."""

    def __init__(self, num_slots: int, hidden: int = 128, frame: str = "object", spectral_norm: bool = False):
        super().__init__()
        if frame not in FRAMES:
            raise ValueError(f"unknown frame {frame!r}; use one of {', '.join(FRAMES)}")
        self.num_slots, self.frame = num_slots, frame

        def linear(c_in: int, c_out: int) -> nn.Module:
            layer = nn.Linear(c_in, c_out)
            return nn.utils.parametrizations.spectral_norm(layer) if spectral_norm else layer

        self.embed = nn.Sequential(linear(24 + num_slots, hidden), nn.LeakyReLU(0.2),
                                   linear(hidden, hidden), nn.LeakyReLU(0.2))
        self.head = nn.Sequential(linear(2 * hidden, hidden), nn.LeakyReLU(0.2), linear(hidden, 1))

    def forward(self, boxes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, p = boxes.shape[:2]
        x = normalise_boxes(boxes, mask, self.frame).reshape(b, p, 24)
        slot_id = torch.eye(p, dtype=x.dtype, device=x.device).expand(b, -1, -1)
        h = self.embed(torch.cat([x, slot_id], -1))                           # (B, P, H)
        m = mask[..., None]
        big = torch.finfo(h.dtype).max
        h_max = torch.where(m, h, -big).amax(1)
        h_max = torch.where(mask.any(1, keepdim=True), h_max, torch.zeros_like(h_max))
        h_mean = (h * m).sum(1) / m.sum(1).clamp_min(1)
        return self.head(torch.cat([h_max, h_mean], -1)).squeeze(-1)


def d_loss(d_real: torch.Tensor, d_fake: torch.Tensor) -> torch.Tensor:
    """Eq 2: E[(D(b) - 1)^2] + E[D(b_hat)^2]."""
    return ((d_real - 1.0) ** 2).mean() + (d_fake ** 2).mean()


def adv_loss(d_fake: torch.Tensor) -> torch.Tensor:
    """Eq 3: E[(D(b_hat) - 1)^2]."""
    return ((d_fake - 1.0) ** 2).mean()
