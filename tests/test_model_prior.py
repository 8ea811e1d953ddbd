"""The articulation discriminator and test-time adaptation (issue 15): losses and gradients on hand-made inputs,
masking, the box frame, which parameters TTA may move, reset between units, and no ground truth at test time.
Networks are small and random, clouds synthetic: each test takes well under a second or two."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import torch

from contactart_data.conventions.nocs import box_corners
from contactart_data.model.config import ModelConfig, TTAConfig, config_from_dict
from contactart_data.model.discriminator import BoxDiscriminator, adv_loss, d_loss, normalise_boxes
from contactart_data.model.estimator import build_net
from contactart_data.model.metrics import TABLE_METRICS
from contactart_data.model.tta import INPUT_KEYS, adapt, d_scores, tta_parameters, tta_predict

TINY = {"sa": [[32, 0.2, 8, [16, 16, 32]], [None, 0.0, 0, [32, 64]]], "fp": [[64, 32], [32, 32]],
        "head_hidden": 32, "rot_hidden": 32}


def _config(**tta) -> ModelConfig:
    return config_from_dict({"net": TINY, "tta": {"steps": 2, "lr": 1e-2, **tta}})


def _boxes(b=4, p=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, p, 3, generator=g)
    e = 0.1 + torch.rand(b, p, 3, generator=g)
    return torch.from_numpy(box_corners(c.numpy(), e.numpy())).float()


def test_lsgan_losses_and_gradients_by_hand():
    ones, zeros = torch.ones(5), torch.zeros(5)
    assert float(d_loss(ones, zeros)) == 0.0 and float(d_loss(zeros, ones)) == 2.0
    assert float(adv_loss(ones)) == 0.0 and float(adv_loss(zeros)) == 1.0
    x = torch.tensor([0.0, 0.5, 2.0], requires_grad=True)
    adv_loss(x).backward()
    assert torch.allclose(x.grad, 2 * (x.detach() - 1) / 3)          # d/dx mean((x - 1)^2)
    r = torch.tensor([0.2, 1.0], requires_grad=True)
    f = torch.tensor([0.3, -0.5], requires_grad=True)
    d_loss(r, f).backward()
    assert torch.allclose(r.grad, 2 * (r.detach() - 1) / 2) and torch.allclose(f.grad, 2 * f.detach() / 2)


def test_discriminator_ignores_masked_slots_and_object_frame_is_place_and_size_free():
    torch.manual_seed(0)
    disc = BoxDiscriminator(3, hidden=16, frame="object")
    boxes = _boxes()
    mask = torch.tensor([[True, True, False]] * 4)
    other = boxes.clone()
    other[:, 2] = 100.0 * torch.randn(4, 8, 3)                         # anything in the masked slot
    assert torch.equal(disc(boxes, mask), disc(other, mask))
    zeros = boxes.clone()
    zeros[:, 2] = 0.0
    assert torch.equal(disc(boxes, mask), disc(zeros, mask))
    moved = 2.5 * boxes + torch.tensor([1.0, -3.0, 0.5])
    assert torch.allclose(disc(moved, mask), disc(boxes, mask), atol=1e-5)
    n = normalise_boxes(boxes, mask, "object")
    assert torch.allclose(n[:, :2].mean((1, 2)), torch.zeros(4, 3), atol=1e-6)
    cam = BoxDiscriminator(3, hidden=16, frame="camera")
    assert not torch.allclose(cam(moved, mask), cam(boxes, mask))
    # gradients reach the unmasked slots only
    b = boxes.clone().requires_grad_(True)
    disc(b, mask).sum().backward()
    assert b.grad[:, 2].abs().max() == 0 and b.grad[:, :2].abs().max() > 0


def _cloud_batch(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 128, 3, generator=g) * torch.tensor([0.15, 0.1, 0.05]) + torch.tensor([0.0, 0.0, 0.8])
    return {"points": pts, "n_valid": torch.full((n,), 128)}


def _nets(config):
    torch.manual_seed(1)
    net = build_net(config, 3).eval()
    for m in net.modules():                          # running statistics as a trained net would have them
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_var.fill_(0.5)
    disc = BoxDiscriminator(3, hidden=16)
    mean_box = _boxes(1, 3)[0] * 0.5 + 0.25
    return net, disc, mean_box


@pytest.mark.parametrize("which", ["all", "heads", "norm"])
def test_a_tta_step_moves_only_the_allowed_parameters(which):
    cfg = _config(params=which, steps=1)
    net, disc, box = _nets(cfg)
    # what each choice allows, by name, independently of tta_parameters
    bn = {f"{m}.{q}" for m, mod in net.named_modules() if isinstance(mod, torch.nn.BatchNorm1d | torch.nn.BatchNorm2d)
          for q in ("weight", "bias")}
    every = {n for n, _ in net.named_parameters()}
    names = {"all": every, "heads": {n for n in every if n.split(".")[0] in ("seg_head", "nocs_head", "rot_head")},
             "norm": bn}[which]
    assert {n for n, p in net.named_parameters() if id(p) in {id(q) for q in tta_parameters(net, which)}} == names
    before = {k: v.clone() for k, v in net.state_dict().items()}
    d_before = {k: v.clone() for k, v in disc.state_dict().items()}
    b = _cloud_batch(1)
    adapt(net, disc, b["points"], b["n_valid"], box, cfg.tta)
    after = net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed, "the step moved nothing"
    assert changed <= names, sorted(changed - names)
    assert all(torch.equal(d_before[k], v) for k, v in disc.state_dict().items())     # D is frozen


def test_reset_keeps_units_apart_and_no_reset_would_leak():
    cfg = _config(params="all", steps=3)
    net, disc, box = _nets(cfg)
    b = _cloud_batch(2)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    both = tta_predict(net, disc, b, box, cfg, units=[[0], [1]])
    alone = tta_predict(net, disc, {k: v[1:] for k, v in b.items()}, box, cfg, units=[[0]])
    assert torch.equal(both["rot"][1], alone["rot"][0]) and torch.equal(both["trans"][1], alone["trans"][0])
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())   # the net is handed back unchanged
    leaky = dataclasses.replace(cfg, tta=dataclasses.replace(cfg.tta, reset=False))
    chained = tta_predict(net, disc, b, box, leaky, units=[[0], [1]])
    assert not torch.equal(chained["rot"][1], alone["rot"][0])
    plain = tta_predict(net, disc, b, box, dataclasses.replace(cfg, tta=TTAConfig(steps=0)))
    assert not torch.equal(plain["rot"], both["rot"])                           # TTA did something


def test_d_scores_before_and_after_tta_and_no_change_to_predictions():
    """tta_predict's optional D scores (the eval's "is D saturated or fooled" figure): one before and one after
    per sample, equal to D's score of the un-adapted and of the adapted net (adapted here by hand), and asking
    for them changes no prediction."""
    cfg = _config(params="all", steps=3)
    net, disc, box = _nets(cfg)
    b = _cloud_batch(3)
    scores: dict = {}
    scored = tta_predict(net, disc, b, box, cfg, scores=scores)
    plain = tta_predict(net, disc, b, box, cfg)
    for k in ("rot", "scale", "trans", "boxes"):
        assert torch.equal(scored[k], plain[k]), k
    assert len(scores["before"]) == len(scores["after"]) == 3 and scores["seconds"] > 0
    before = torch.tensor(scores["before"])
    assert torch.allclose(before, d_scores(net, disc, b["points"], b["n_valid"], box), atol=1e-6)
    for i in range(3):
        adapted = copy.deepcopy(net)
        adapt(adapted, disc, b["points"][i:i + 1], b["n_valid"][i:i + 1], box, cfg.tta)
        mine = d_scores(adapted, disc, b["points"][i:i + 1], b["n_valid"][i:i + 1], box)
        assert abs(float(mine[0]) - scores["after"][i]) < 1e-6 and abs(float(mine[0]) - before[i]) > 1e-4

def test_spectral_norm_discriminator_has_unit_layers_and_round_trips():
    """adv.spectral_norm: after D's training-mode passes (power iterations), every linear layer's largest
    singular value is 1; the state dict loads into a fresh spectrally normalised D with the same scores."""
    torch.manual_seed(0)
    disc = BoxDiscriminator(3, hidden=16, spectral_norm=True).train()
    boxes, mask = _boxes(), torch.tensor([[True, True, False]] * 4)
    with torch.no_grad():                     # raw weights 10x larger: the normalised layers do not follow
        for name, q in disc.named_parameters():
            if name.endswith("original"):
                q.mul_(10.0)
    for _ in range(50):
        disc(boxes, mask)
    linears = [m for m in disc.modules() if isinstance(m, torch.nn.Linear)]
    sigmas = [float(torch.linalg.matrix_norm(m.weight.detach(), 2)) for m in linears]
    raw = [float(torch.linalg.matrix_norm(m.parametrizations.weight.original.detach(), 2)) for m in linears]
    assert len(sigmas) == 4 and all(abs(x - 1) < 1e-2 for x in sigmas) and min(raw) > 5, (sigmas, raw)
    disc.eval()
    other = BoxDiscriminator(3, hidden=16, spectral_norm=True)
    other.load_state_dict(disc.state_dict())
    assert torch.equal(other.eval()(boxes, mask), disc(boxes, mask))

def test_poisoned_ground_truth_leaves_tta_unchanged():
    cfg = _config(params="norm", steps=2)
    net, disc, box = _nets(cfg)
    b = _cloud_batch(3)
    gt = {"seg_slot": torch.randint(0, 5, (3, 128)), "nocs": torch.rand(3, 128, 3), "part_rot": torch.eye(3).repeat(3, 3, 1, 1),
          "boxes": _boxes(3), "slot_valid": torch.ones(3, 3, dtype=torch.bool),
          "slot_visible": torch.ones(3, 3, dtype=torch.bool), "part_center": torch.rand(3, 3, 3)}
    clean = tta_predict(net, disc, {**b, **gt}, box, cfg)
    poisoned = {**b, **{k: (torch.full_like(v, float("nan")) if v.is_floating_point() else torch.zeros_like(v))
                        for k, v in gt.items()}}
    assert set(poisoned) - set(INPUT_KEYS) == set(gt)
    again = tta_predict(net, disc, poisoned, box, cfg)
    for k in ("rot", "scale", "trans", "boxes"):
        assert torch.equal(clean[k], again[k]), k


def _tta_results(cats: dict[str, tuple[float, float]]) -> dict:
    """A results.json of `contactart eval --tta` whose every metric is a (w/o, w/) pair per category."""
    return {"categories": {c: {k: a for k, _, _ in TABLE_METRICS} for c, (a, _) in cats.items()},
            "categories_tta": {c: {k: b for k, _, _ in TABLE_METRICS} for c, (_, b) in cats.items()}}


def test_tta_table_means_stds_and_improved_counts():
    """tools/tta_table.py (docs/results.md's Table 7 over seeds): mean ± sample std per category, the change of
    the means, the seeds in which TTA moved each metric the right way, and the Average's std per seed index."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("tta_table", Path(__file__).parents[1] / "tools" / "tta_table.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    runs = [_tta_results({"laptop": (10.0, 8.0), "safe": (20.0, 22.0)}),
            _tta_results({"laptop": (14.0, 14.0), "safe": (30.0, 31.0)})]
    rows = tool.table_rows(tool.seed_values(runs))
    by = {}
    cat = None
    for r in rows:
        cat = r[0] or cat
        by[(cat, r[1])] = r
    lap_r = by[("laptop", "R_err ↓")]
    assert lap_r[2:] == ["2", "12.00 ± 2.83", "11.00 ± 4.24", "-8.3", "1/2"]   # 8 < 10 better, 14 == 14 not
    assert by[("laptop", "mIoU ↑")][6] == "0/2"                                # up is better for mIoU
    assert by[("safe", "mIoU ↑")][6] == "2/2" and by[("safe", "R_err ↓")][6] == "0/2"
    # Average per seed: (10+20)/2=15, (14+30)/2=22 -> 18.5 ± 4.95; w/: 15, 22.5 -> 18.75 ± 5.30
    assert by[("Average", "R_err ↓")][3:6] == ["18.50 ± 4.95", "18.75 ± 5.30", "+1.4"]
    # unequal seed counts: the Average is the mean of the category means, without a std
    rows = tool.table_rows(tool.seed_values(runs + [_tta_results({"laptop": (12.0, 9.0)})]))
    avg = [r for r in rows if r[0] == "Average"][0]
    assert avg[3] == f"{(12.0 + 25.0) / 2:.2f}" and "±" not in avg[4]
    with pytest.raises(SystemExit, match="no TTA figures"):
        tool.seed_values([{"categories": {"laptop": {}}}])
