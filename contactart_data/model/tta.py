"""Test-time adaptation of the object pose (paper Sec 4.4): the discriminator D frozen, its adversarial loss
alone (Eq 3) back-propagated into the estimator, per unit (a frame, or an episode-view's frames), with the
weights restored before each unit when `tta.reset`. Nothing here reads ground truth: the inputs are the
points (and the count of valid points), and D's mask is the network's own segmentation.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Iterator

import torch
from torch import nn

from contactart_data.errors import ContactArtError
from contactart_data.model.config import ModelConfig, TTAConfig
from contactart_data.model.discriminator import BoxDiscriminator, adv_loss
from contactart_data.model.estimator import PartPoseNet, differentiable_boxes, predict, predicted_visible
from contactart_data.model.metrics import MIN_POINTS

# The only sample keys TTA may read (the poisoned-GT test replaces every other key).
INPUT_KEYS = ("points", "n_valid")


def tta_parameters(net: PartPoseNet, which: str) -> Iterator[nn.Parameter]:
    """The parameters `tta.params` lets move: all, the three heads, or the BatchNorm affine parameters."""
    if which == "all":
        yield from net.parameters()
    elif which == "heads":
        for head in (net.seg_head, net.nocs_head, net.rot_head):
            if head is not None:
                yield from head.parameters()
    elif which == "norm":
        for m in net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                yield from m.parameters()
    else:
        raise ContactArtError(f"unknown tta.params {which!r}; use all, heads or norm")


def adapt(net: PartPoseNet, disc: BoxDiscriminator, points: torch.Tensor, n_valid: torch.Tensor,
          mean_box: torch.Tensor, tta: TTAConfig) -> list[float]:
    """Run `tta.steps` Adam steps of L_adv on one unit (points (B, N, 3)), in place; returns the losses.
    The network stays in eval mode (BatchNorm on its running statistics: a unit may be a single frame)."""
    if net.rot_head is None:
        raise ContactArtError("TTA needs the estimator's rotation head (method contactart), not the ANCSH baseline")
    net.eval()
    disc.eval()
    for p in disc.parameters():
        p.requires_grad_(False)
    params = list(tta_parameters(net, tta.params))
    opt = torch.optim.Adam(params, lr=tta.lr)
    losses = []
    for _ in range(tta.steps):
        out = net(points)
        boxes = differentiable_boxes(out, points, mean_box)
        mask = predicted_visible(out, n_valid, MIN_POINTS)
        loss = adv_loss(disc(boxes, mask))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        # A near-degenerate part (its NOCS nearly constant) gives a huge scale and gradient; clip the step, and
        # stop adapting a unit whose loss or gradient is no longer finite rather than write NaN weights.
        norm = torch.nn.utils.clip_grad_norm_(params, tta.grad_clip)
        if not (torch.isfinite(loss) and torch.isfinite(norm)):
            break
        opt.step()
        losses.append(float(loss.detach()))
    return losses


@torch.no_grad()
def d_scores(net: PartPoseNet, disc: BoxDiscriminator, points: torch.Tensor, n_valid: torch.Tensor,
             mean_box: torch.Tensor) -> torch.Tensor:
    """(B,) D's score of the estimator's boxes as TTA judges them (differentiable boxes, predicted mask): 1 is
    "looks like the ground truth", 0 "looks estimated" (Eq 2's targets). No ground truth is read."""
    was = net.training
    net.eval()
    out = net(points)
    scores = disc(differentiable_boxes(out, points, mean_box), predicted_visible(out, n_valid, MIN_POINTS))
    net.train(was)
    return scores


def tta_predict(net: PartPoseNet, disc: BoxDiscriminator, batch: dict[str, torch.Tensor], mean_box: torch.Tensor,
                config: ModelConfig, units: list[list[int]] | None = None,
                generator: torch.Generator | None = None,
                scores: dict[str, list[float]] | None = None) -> dict[str, torch.Tensor]:
    """Predictions after TTA for every sample of `batch` (only INPUT_KEYS are read): each unit (a list of
    sample indices; default one per sample) is adapted, predicted and, with `tta.reset`, undone. With
    `scores` (a dict), D's score of each sample before and after its unit's adaptation is appended to
    scores["before"] and scores["after"] (`d_scores`: two more forward passes a unit, their time added to
    scores["seconds"]), to tell whether TTA moved the estimates towards what D accepts."""
    tta = config.tta
    points, n_valid = batch["points"], batch["n_valid"]
    units = units if units is not None else [[i] for i in range(len(points))]
    start = copy.deepcopy(net.state_dict())
    parts: list[tuple[list[int], dict[str, torch.Tensor]]] = []

    def score(key: str, idx: torch.Tensor) -> None:
        if scores is not None:
            t0 = time.perf_counter()
            scores.setdefault(key, []).extend(d_scores(net, disc, points[idx], n_valid[idx], mean_box).tolist())
            # so that a TTA time can leave the scoring out
            scores["seconds"] = scores.get("seconds", 0.0) + time.perf_counter() - t0

    for unit in units:
        idx = torch.tensor(unit, dtype=torch.long)
        if tta.reset:
            net.load_state_dict(start)
        score("before", idx)
        adapt(net, disc, points[idx], n_valid[idx], mean_box, tta)
        score("after", idx)
        parts.append((unit, predict(net, points[idx], mean_box, config, generator=generator)))
    net.load_state_dict(start)
    out: dict[str, torch.Tensor] = {}
    order = torch.tensor([i for unit, _ in parts for i in unit], dtype=torch.long)
    for k in parts[0][1]:
        cat = torch.cat([r[k] for _, r in parts])
        out[k] = torch.empty_like(cat)
        out[k][order] = cat
    return out
