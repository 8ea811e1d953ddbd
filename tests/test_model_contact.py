"""The contact prior's math (issue 16): the forward noising against its closed form, a tiny model that must
reproduce a toy contact pattern, the Chamfer term against brute force, and the refinement's fixed points.
All in seconds; the refinement on real frames is in tests/test_model_train.py (it needs the labelled store)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from contactart_data.model.config import ConfigError, ContactConfig, HandConfig, ModelConfig, config_from_dict
from contactart_data.model.contact import (
    ContactHead,
    alphas_cumprod,
    contact_scores,
    noise_schedule,
    q_sample,
)
from contactart_data.model.hand_refine import chamfer, free_space, pose_hands, procrustes_align, refine_hands


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_forward_noising_matches_the_closed_form(kind):
    """Running q(x_t | x_{t-1}) = N(sqrt(1 - beta_t) x_{t-1}, beta_t) step by step from x0 must give the
    marginal N(sqrt(abar_t) x0, 1 - abar_t) that q_sample draws from, at every t."""
    steps = 50
    betas = noise_schedule(steps, kind)
    abar = alphas_cumprod(betas)
    assert torch.allclose(abar, torch.cumprod(1 - betas, 0))
    if kind == "cosine":       # Nichol & Dhariwal's alpha_bar, where no beta is clipped
        s = 0.008
        f = lambda t: math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
        for t in (1, 10, 25, 40):
            assert abar[t - 1].item() == pytest.approx(f(t) / f(0), rel=1e-9)
    g = torch.Generator().manual_seed(0)
    m = 200_000
    x0 = torch.where(torch.rand(m, generator=g, dtype=torch.float64) < 0.3, 1.0, -1.0).double()
    x = x0.clone()
    for t in range(steps):
        x = (1 - betas[t]).sqrt() * x + betas[t].sqrt() * torch.randn(m, generator=g, dtype=torch.float64)
        if t in (0, 9, 24, steps - 1):
            # residual after removing the closed-form mean: zero mean, variance 1 - abar_t, independent of x0
            r = x - abar[t].sqrt() * x0
            sd = math.sqrt(1 - abar[t].item())
            assert abs(r.mean().item()) < 5 * sd / math.sqrt(m)
            assert r.var().item() == pytest.approx(1 - abar[t].item(), rel=0.02)
            assert abs(torch.corrcoef(torch.stack([r, x0]))[0, 1].item()) < 0.01
    # q_sample is the formula itself
    t_idx = torch.tensor([0, 10, 49])
    x0s, noise = torch.tensor([[1.0], [-1.0], [1.0]]), torch.tensor([[0.5], [-0.2], [2.0]])
    got = q_sample(x0s, t_idx, noise, abar.float())
    want = abar.float()[t_idx][:, None].sqrt() * x0s + (1 - abar.float()[t_idx][:, None]).sqrt() * noise
    assert torch.allclose(got, want)


def _toy(n_clouds: int, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Clouds of features z (B, N, 4) with a fixed rule for the contact map: z0 + z1 > 1 (~24% of points)."""
    z = torch.randn(n_clouds, n, 4, generator=g)
    return z, z[..., 0] + z[..., 1] > 1.0


@pytest.mark.parametrize("head", ["diffusion", "affine", "regression"])
def test_a_tiny_model_reproduces_a_toy_contact_pattern(head):
    """Trained on the toy rule, each head's sampled map on new clouds must reach IoU >= 0.9 (the sampler,
    the schedule and the loss agree); an untrained diffusion head must not (the test can fail)."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    # K = 16 generations averaged: with 4 this toy model gave IoU 91.6 (diffusion), with 16 95.0 (measured)
    cfg = ContactConfig(head=head, hidden=64, layers=2, time_dim=16, steps=50, sample_steps=10, samples=16).check()
    net = ContactHead(4, cfg)
    g = torch.Generator().manual_seed(1)
    z_test, c_test = _toy(8, 256, torch.Generator().manual_seed(99))
    if head == "diffusion":
        untrained = net.contacts(z_test, torch.Generator().manual_seed(0))
        assert contact_scores(untrained, c_test)["IoU"] < 50
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 600)
    valid = torch.ones(16, 256, dtype=torch.bool)
    for _ in range(600):
        z, c = _toy(16, 256, g)
        loss = net.loss(z, c, valid, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    pred = net.contacts(z_test, torch.Generator().manual_seed(0))
    scores = contact_scores(pred, c_test)
    assert scores["IoU"] >= 90.0, scores


def test_sampling_is_seeded_and_ddpm_agrees_with_ddim():
    torch.manual_seed(0)
    net = ContactHead(4, ContactConfig(head="diffusion", hidden=32, layers=2, time_dim=16, steps=20,
                                       sample_steps=5).check())
    z = torch.randn(2, 64, 4)
    a = net.sample(z, torch.Generator().manual_seed(3))
    b = net.sample(z, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == (2, 64) and 0 <= a.min() and a.max() <= 1
    net.config = ContactConfig(head="diffusion", hidden=32, layers=2, time_dim=16, steps=20, sampler="ddpm")
    c = net.sample(z, torch.Generator().manual_seed(3))
    assert c.shape == (2, 64) and torch.isfinite(c).all()


def test_contact_scores_by_hand():
    pred = torch.tensor([True, True, False, False, True])
    true = torch.tensor([True, False, True, False, True])
    s = contact_scores(pred, true)
    assert (s["precision"], s["recall"]) == pytest.approx((200 / 3, 200 / 3))
    assert s["F1"] == pytest.approx(200 / 3) and s["IoU"] == pytest.approx(50.0)
    valid = torch.tensor([True, True, True, True, False])    # the last point repeats an earlier one
    s = contact_scores(pred, true, valid)
    assert s["IoU"] == pytest.approx(100 / 3) and s["true_points"] == 2
    none = contact_scores(torch.zeros(5, dtype=torch.bool), true)    # predicting nothing scores 0, not 100
    assert none["precision"] == 0.0 and none["recall"] == 0.0 and none["F1"] == 0.0
    empty = contact_scores(torch.zeros(5, dtype=torch.bool), torch.zeros(5, dtype=torch.bool))
    assert empty["precision"] == empty["IoU"] == 100.0


def test_contact_placement_by_hand():
    """Two frames: frame 0 has true contacts on part 2, and predictions on part 2 (1 cm away) and part 3 (10 cm
    away); frame 1 has no true contact and one prediction. Shares by hand."""
    from contactart_data.model.contact import contact_placement

    pts = torch.zeros(2, 4, 3)
    pts[0, 1, 0], pts[0, 2, 0] = 0.01, 0.10
    part = torch.tensor([[2, 2, 3, 3], [2, 2, 2, 2]])
    true = torch.tensor([[True, False, False, False], [False] * 4])
    pred = torch.tensor([[False, True, True, False], [True, False, False, False]])
    got = contact_placement(pred, true, pts, part, near=0.02)
    assert got["in_contact_frames"] == pytest.approx(200 / 3)
    assert got["on_contact_part"] == pytest.approx(50.0) and got["near"] == pytest.approx(50.0)
    assert got["median_mm"] == pytest.approx(10.0)                  # torch's median: the lower of 10 and 100
    assert got["frames_without_prediction"] == 0.0
    none = contact_placement(torch.zeros(2, 4, dtype=torch.bool), true, pts, part)
    assert none["in_contact_frames"] is None and none["median_mm"] is None
    assert none["frames_without_prediction"] == 100.0


def test_chamfer_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    verts = torch.randn(3, 40, 3, generator=g, dtype=torch.float64)
    pts = torch.randn(3, 7, 3, generator=g, dtype=torch.float64)
    mask = torch.tensor([[True] * 7, [True, False, True, False, True, False, False], [False] * 7])
    got = chamfer(verts, pts, mask)
    got_one = chamfer(verts, pts, mask, "points_to_hand")
    for b in range(3):
        c = pts[b][mask[b]].numpy()
        v = verts[b].numpy()
        if len(c) == 0:
            assert got[b].item() == 0.0 and got_one[b].item() == 0.0
            continue
        to_c = np.mean([min(np.linalg.norm(vi - cj) for cj in c) for vi in v])
        to_v = np.mean([min(np.linalg.norm(cj - vi) for vi in v) for cj in c])
        assert got[b].item() == pytest.approx(to_c + to_v, rel=1e-12)
        assert got_one[b].item() == pytest.approx(to_v, rel=1e-12)


def test_margin_and_free_space_match_brute_force():
    """hand.margin: a contact point costs max(0, d - margin); hand.w_free's term: the mean over the free points
    of max(0, margin - d), d the distance to the nearest hand vertex."""
    g = torch.Generator().manual_seed(1)
    verts = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    pts = torch.randn(2, 9, 3, generator=g, dtype=torch.float64)
    mask = torch.tensor([[True] * 9, [True, True, False, False, True, False, False, False, False]])
    margin = 0.6
    got = chamfer(verts, pts, mask, "points_to_hand", margin)
    free = free_space(verts, pts, mask, margin)
    for b in range(2):
        d = [min(np.linalg.norm(c - v) for v in verts[b].numpy()) for c in pts[b][mask[b]].numpy()]
        assert got[b].item() == pytest.approx(np.mean([max(0.0, x - margin) for x in d]), rel=1e-12)
        assert free[b].item() == pytest.approx(np.mean([max(0.0, margin - x) for x in d]), rel=1e-12)
    assert 0 < free[0].item() and 0 < got[0].item()             # both hinges are active somewhere here


def test_free_space_term_pushes_the_hand_out_of_free_points():
    """With object points not in contact inside the initial hand, hand.w_free > 0 moves the hand away from
    them: their penetration of the margin band falls, and more than with w_free = 0."""
    from contactart_data.hand.layer import HandLayer

    layer = HandLayer()
    pose0, shape = torch.zeros(1, 48), torch.zeros(1, 10)
    trans0 = torch.tensor([[0.0, 0.0, 0.5]])
    verts0 = pose_hands(layer, pose0, shape, trans0)[0]
    contacts, cmask = verts0[:, :3] + 0.005, torch.ones(1, 3, dtype=torch.bool)
    free, fmask = verts0[:, 300:340] + 0.002, torch.ones(1, 40, dtype=torch.bool)
    cfg = HandConfig(iters=30, chamfer="points_to_hand", margin=0.01, lr_trans=1e-3)
    before = free_space(verts0, free, fmask, 0.01).item()
    after = {}
    for w in (0.0, 100.0):
        pose, trans = refine_hands(layer, pose0, shape, trans0, contacts, cmask,
                                   dataclasses.replace(cfg, w_free=w), free, fmask)
        after[w] = free_space(pose_hands(layer, pose, shape, trans)[0], free, fmask, 0.01).item()
    assert after[100.0] < 0.5 * before and after[100.0] < 0.5 * after[0.0], (before, after)


def test_procrustes_undoes_a_similarity_transform():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(2, 21, 3, generator=g, dtype=torch.float64)
    q, _ = torch.linalg.qr(torch.randn(2, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.det(q)[:, None, None]                     # proper rotations
    x = 0.7 * y @ q + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    assert torch.allclose(procrustes_align(x, y), y, atol=1e-10)


def test_empty_contacts_keep_the_initial_hand_bit_for_bit():
    from contactart_data.hand.layer import HandLayer

    layer = HandLayer()
    g = torch.Generator().manual_seed(0)
    pose0 = 0.1 * torch.randn(2, 48, generator=g)
    trans0 = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.6]])
    shape = torch.zeros(2, 10)
    pts = torch.randn(2, 5, 3, generator=g) * 0.01 + trans0[:, None]
    mask = torch.tensor([[False] * 5, [True] * 5])
    pose, trans = refine_hands(layer, pose0, shape, trans0, pts, mask, HandConfig(iters=10))
    assert torch.equal(pose[0], pose0[0]) and torch.equal(trans[0], trans0[0])
    assert not torch.equal(trans[1], trans0[1])             # the frame with contacts moved


def test_refinement_objective_at_the_initial_hand_and_after_refining():
    """refinement_objective is the loss refine_hands minimises: at the initial hand (no init term) it is
    w_chamfer * Chamfer + w_limit * limits, checked against chamfer() directly; after refining it is lower on
    every frame; and, with no contact points, a hand shifted by a known offset costs w_init * |offset|^2 / (5 cm)^2."""
    from contactart_data.hand.layer import HandLayer
    from contactart_data.model.hand_refine import INIT_SIGMA, refinement_objective

    layer = HandLayer()
    g = torch.Generator().manual_seed(2)
    pose0 = torch.zeros(2, 48)
    pose0[:, 3:] = 0.05 * torch.rand(2, 45, generator=g)          # inside the joint limits
    trans0 = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.6]])
    shape = torch.zeros(2, 10)
    verts0 = pose_hands(layer, pose0, shape, trans0)[0]
    pts = verts0[:, ::131] + 0.02
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    cfg = HandConfig(iters=20)
    j0 = refinement_objective(layer, pose0, trans0, shape, pose0, trans0, pts, mask, cfg)
    cd = chamfer(verts0, pts, mask, cfg.chamfer, cfg.margin).double().numpy()
    np.testing.assert_allclose(j0, cfg.w_chamfer * cd, rtol=1e-5)
    pose, trans = refine_hands(layer, pose0, shape, trans0, pts, mask, cfg)
    j1 = refinement_objective(layer, pose, trans, shape, pose0, trans0, pts, mask, cfg)
    assert (j1 < j0).all(), (j0, j1)
    off = torch.tensor([0.03, 0.0, 0.0])
    none = torch.zeros_like(mask)                                  # no contact points: Chamfer 0
    ja = refinement_objective(layer, pose0, trans0 + off, shape, pose0, trans0, pts, none, cfg)
    jb = refinement_objective(layer, pose0, trans0, shape, pose0, trans0, pts, none, cfg)
    np.testing.assert_allclose(jb, 0.0, atol=1e-12)
    np.testing.assert_allclose(ja, cfg.w_init * 0.03 ** 2 / INIT_SIGMA ** 2, rtol=1e-4)


@pytest.mark.parametrize("head", ["regression", "diffusion"])
def test_pos_weight_weights_the_contact_points(head):
    """contact.pos_weight w: the loss is the mean over valid points with weight w on contact points, 1 elsewhere
    (w = 1: the plain mean), for the BCE and for L_diff alike (the same draw of t and noise by the seed)."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, 6, 8, generator=g)
    contact = torch.tensor([[True, False, False, False, True, False], [False] * 5 + [True]])
    valid = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    torch.manual_seed(0)
    plain = ContactHead(8, ContactConfig(head=head)).eval()
    weighted = ContactHead(8, ContactConfig(head=head, pos_weight=5.0)).eval()
    weighted.load_state_dict(plain.state_dict())
    if head == "regression":
        logit = plain.net(z.transpose(1, 2))[:, 0]
        per_point = torch.nn.functional.binary_cross_entropy_with_logits(logit, contact.float(), reduction="none")
    else:
        x0, gen = contact.float() * 2 - 1, torch.Generator().manual_seed(3)
        t = torch.randint(0, plain.config.steps, (2,), generator=gen)
        noise = torch.randn(x0.shape, generator=gen)
        per_point = (plain.eps(z, q_sample(x0, t, noise, plain.abar), t) - noise) ** 2
    w = valid.float() * torch.where(contact, 5.0, 1.0)
    expect = (per_point * w).sum() / w.sum()
    got = weighted.loss(z, contact, valid, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(got, expect, rtol=1e-5), (got, expect)
    assert not torch.allclose(plain.loss(z, contact, valid, generator=torch.Generator().manual_seed(3)), expect,
                              rtol=1e-3)
    with pytest.raises(ConfigError, match="pos_weight"):
        ContactConfig(head=head, pos_weight=0.0).check()


def test_seg_hand_weights_the_hand_points_in_the_segmentation_loss():
    """loss.seg_hand w: the segmentation CE is the weighted mean with weight w on hand points (label SEG_HAND) and
    1 elsewhere; w = 1 is the plain CE the paper writes. NOCS is untouched."""
    from contactart_data.conventions.slots import SEG_HAND
    from contactart_data.model.config import LossConfig
    from contactart_data.model.estimator import pose_loss

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 7, 5, generator=g)                           # 2 clouds, 7 points, 5 classes
    seg = torch.tensor([[0, 1, 1, 2, 3, 4, 2], [1, 0, 0, 0, 2, 3, 4]])
    out = {"seg_logits": logits, "nocs": torch.rand(2, 7, 3, 3, generator=g)}
    batch = {"seg_slot": seg, "nocs": torch.rand(2, 7, 3, generator=g)}
    per_point = torch.nn.functional.cross_entropy(logits.reshape(-1, 5), seg.reshape(-1), reduction="none")
    w = torch.where(seg.reshape(-1) == SEG_HAND, 6.0, 1.0)
    _, plain = pose_loss(out, batch, LossConfig())
    _, weighted = pose_loss(out, batch, LossConfig(seg_hand=6.0))
    assert plain["seg"] == pytest.approx(float(per_point.mean()), rel=1e-6)
    assert weighted["seg"] == pytest.approx(float((per_point * w).sum() / w.sum()), rel=1e-6)
    assert abs(weighted["seg"] - plain["seg"]) > 1e-3
    assert weighted["nocs"] == plain["nocs"]
    with pytest.raises(ConfigError, match="seg_hand"):
        LossConfig(seg_hand=-1.0).check()


def test_hand_proximity_feature():
    """contact.hand_feature: one more channel for the contact head, each point's distance to the nearest point
    segmented as hand over HAND_REACH, clipped to 1 (1 everywhere without a hand point); a bad value refused."""
    from contactart_data.model.estimator import HAND_REACH, build_net, hand_proximity

    pts = torch.tensor([[[0.0, 0, 0], [0.03, 0, 0], [0.0, 0.04, 0], [0.5, 0, 0]]])
    seg = torch.zeros(1, 4, 4)
    seg[0, 0, 1] = 5.0                                               # point 0 is hand, the rest background
    got = hand_proximity(pts, seg)
    assert torch.allclose(got, torch.tensor([[0.0, 0.03 / HAND_REACH, 0.04 / HAND_REACH, 1.0]]))
    assert torch.equal(hand_proximity(pts, torch.zeros(1, 4, 4)), torch.ones(1, 4))
    for flag, extra in ((False, 0), (True, 1)):
        net = build_net(ModelConfig(contact=ContactConfig(head="diffusion", hand_feature=flag)).check(), 2).eval()
        x = torch.randn(2, 64, 3, generator=torch.Generator().manual_seed(0)) * 0.1
        with torch.no_grad():
            out = net(x)
        assert out["point_feat"].shape[-1] == net.backbone.point_channels + extra
        if flag:                                                     # the estimator's own segmentation
            assert torch.equal(out["point_feat"][..., -1], hand_proximity(x, out["seg_logits"]))
    with pytest.raises(ConfigError, match="hand_feature"):
        ContactConfig(head="diffusion", hand_feature=3).check()


def test_global_refinement_keeps_the_fingers():
    """hand.refine=global moves the hand (rotation and translation) toward the contacts but leaves every finger
    angle as initialised (to 1e-6 rad: the pose goes through Euler angles and back); refine=all moves them."""
    from contactart_data.hand.layer import HandLayer
    from contactart_data.model.hand_refine import pose_to_euler

    layer = HandLayer()
    g = torch.Generator().manual_seed(1)
    pose0 = 0.1 * torch.randn(1, 48, generator=g)
    trans0 = torch.tensor([[0.0, 0.0, 0.5]])
    pts = layer(pose=pose0, shape=torch.zeros(1, 10), trans=trans0 + 0.03).vertices[:, ::97]
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    fingers0 = pose_to_euler(pose0.double().numpy())[1]
    for refine, moved in (("global", False), ("all", True)):
        pose, trans = refine_hands(layer, pose0, torch.zeros(1, 10), trans0, pts, mask,
                                   HandConfig(iters=30, refine=refine))
        change = np.abs(pose_to_euler(pose.double().numpy())[1] - fingers0).max()
        assert (change > 1e-3) if moved else (change < 1e-6), (refine, change)
        assert float((trans - trans0).norm()) > 1e-3        # the hand moved toward the shifted points
    with pytest.raises(ConfigError, match="hand.refine"):
        HandConfig(refine="fingers").check()


def test_contact_config_refusals():
    with pytest.raises(ConfigError, match="contact.head"):
        config_from_dict({"contact": {"head": "gan"}})
    with pytest.raises(ConfigError, match="sample_steps"):
        config_from_dict({"contact": {"head": "diffusion", "steps": 10, "sample_steps": 20}})
    with pytest.raises(ConfigError, match="hand.inits"):
        config_from_dict({"hand": {"inits": ["frankmocap"]}})
    assert ModelConfig().contact.head == "none"


def test_the_contact_loss_reaches_the_backbone_and_a_checkpoint_keeps_the_head():
    """L_diff trains the estimator's PointNet++ too (paper Eq 8: end to end); without a contact head the net
    has no contact parameters, so old checkpoints still load."""
    from contactart_data.model.estimator import build_net

    tiny = {"sa": [[32, 0.1, 8, [16, 16]], [None, 0.0, 0, [16, 32]]], "fp": [[32, 16], [16, 16]],
            "head_hidden": 16, "rot_hidden": 16}
    cfg = config_from_dict({"net": tiny, "contact": {"head": "diffusion", "hidden": 16, "layers": 1}})
    torch.manual_seed(0)
    net = build_net(cfg, 2)
    pts = torch.randn(2, 64, 3) * 0.1
    out = net(pts)
    contact = torch.rand(2, 64) < 0.2
    loss = net.contact.loss(out["point_feat"], contact, torch.ones(2, 64, dtype=torch.bool),
                            torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in net.backbone.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in net.seg_head.parameters())
    plain = build_net(config_from_dict({"net": tiny}), 2)
    assert not any(k.startswith("contact.") for k in plain.state_dict())
    assert any(k.startswith("contact.") for k in net.state_dict())


def test_a_run_differing_only_in_evaluation_settings_resumes(tmp_path):
    """hand.* and the contact sampling settings do not change training, so a run resumes across them; a
    structural contact setting does not."""
    from contactart_data.errors import ContactArtError
    from contactart_data.model.train import _resume

    base = {"runs_dir": str(tmp_path), "contact": {"head": "diffusion"}}
    cfg = config_from_dict(base)
    run = tmp_path / "estimator" / "laptop"
    step = run / "step-000001"
    step.mkdir(parents=True)
    import yaml

    (step / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    torch.save({"step": 1, "optimizer": {}}, step / "train_state.pt")
    (run / "last").symlink_to("step-000001")
    same = config_from_dict({**base, "contact": {"head": "diffusion", "threshold": 0.1, "samples": 8},
                             "hand": {"iters": 5, "inits": ["mediapipe"]}})
    assert _resume(run, same)[1] == 1
    with pytest.raises(ContactArtError, match="contact.hidden"):
        _resume(run, config_from_dict({**base, "contact": {"head": "diffusion", "hidden": 64}}))


def _hand_results(f1: float, mpjpe: float) -> dict:
    cols = {k: {"contact": {"MPJPE": mpjpe + d, "MPVPE": mpjpe + d, "PA-MPJPE": 10.0}}
            for k, d in (("init", 10.0), ("closest", 5.0), ("predicted", 0.0), ("gt_contacts", 1.0))}
    return {"categories": {"laptop": {"contact": {"precision": f1, "recall": f1, "F1": f1, "IoU": f1},
                                      "hands": {"settings": {"noisy_gt": {"frames": 3, "columns": cols}}}}}}


def test_hand_table_over_seeds(tmp_path, monkeypatch, capsys):
    """tools/hand_table.py (docs/results.md's Table 4): several files under one name are seeds, each cell their
    mean ± sample std; one file prints plain values."""
    import importlib.util
    import json
    import sys
    from pathlib import Path

    tools = Path(__file__).parents[1] / "tools"
    monkeypatch.syspath_prepend(str(tools))
    spec = importlib.util.spec_from_file_location("hand_table", tools / "hand_table.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    paths = []
    for k, (f1, mpjpe) in enumerate([(10.0, 50.0), (14.0, 54.0)]):
        paths.append(tmp_path / f"r{k}.json")
        paths[-1].write_text(json.dumps(_hand_results(f1, mpjpe)))
    monkeypatch.setattr(sys, "argv", ["hand_table.py", f"Ours={paths[0]},{paths[1]}", f"Regression={paths[0]}"])
    tool.main()
    out = capsys.readouterr().out
    assert "| laptop | Ours | 12.00 ± 2.83 |" in out and "| laptop | Regression | 10.00 |" in out
    # MPJPE: Init 60/64, Closest 55/59, Ours 50/54 (std 2.83), Regression 50 (one file), GT contacts 51/55
    assert "| MPJPE | 62.0 ± 2.8 | 57.0 ± 2.8 | 52.0 ± 2.8 | 50.0 | 53.0 ± 2.8 |" in out
    # a file of another category (one eval per category) under the same names: its own rows, laptop's unchanged,
    # and the mean over the two categories
    drawer = _hand_results(20.0, 70.0)
    drawer["categories"] = {"drawer": drawer["categories"]["laptop"]}
    (tmp_path / "d.json").write_text(json.dumps(drawer))
    monkeypatch.setattr(sys, "argv", ["hand_table.py", f"Ours={paths[0]},{paths[1]},{tmp_path / 'd.json'}",
                                      f"Regression={paths[0]},{tmp_path / 'd.json'}"])
    tool.main()
    out = capsys.readouterr().out
    assert "| laptop | Ours | 12.00 ± 2.83 |" in out and "| drawer | Ours | 20.00 |" in out
    assert "| MPJPE | 62.0 ± 2.8 | 57.0 ± 2.8 | 52.0 ± 2.8 | 50.0 | 53.0 ± 2.8 |" in out
    assert "| Mean | MPJPE | 71.0 | 66.0 | 61.0 | 60.0 | 62.0 |" in out    # (62 + 80) / 2, ...
    # a missing or corrupt results file: one line naming it, exit 2
    (tmp_path / "bad.json").write_text("{not json")
    for path, message in ((tmp_path / "none.json", "no results file"), (tmp_path / "bad.json", "not valid JSON")):
        monkeypatch.setattr(sys, "argv", ["hand_table.py", f"Ours={paths[0]},{path}"])
        with pytest.raises(SystemExit) as exc:
            tool.main()
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_true_contacts_refuse_a_radius_beyond_the_exact_range():
    """contact.radius past the label set's `contact_exact` would count points whose stored distance is only a
    lower bound: a one-line error naming the fix; within the range, the points under the radius."""
    from contactart_data.errors import ContactArtError
    from contactart_data.model.data import true_contacts

    t = {"contact": torch.tensor([[True, False, False, False]]), "seg_slot": torch.tensor([[2, 2, 2, 1]]),
         "contact_dist": torch.tensor([[0.004, 0.015, 0.025, 0.001]]), "n_valid": torch.tensor([4]),
         "points": torch.zeros(1, 4, 3)}
    assert true_contacts({**t, "contact_exact": torch.tensor([0.03])}, 0.02).tolist() == [[True, True, False, False]]
    with pytest.raises(ContactArtError, match=r"contact.radius 0.02 m is beyond the 0.01 m .*relabel"):
        true_contacts({**t, "contact_exact": torch.tensor([0.01])}, 0.02)
    assert true_contacts({**t, "contact_exact": torch.tensor([0.01])}, None).tolist() == [[True, False, False, False]]
    # the check train runs before its first step: the same refusal, and a mixed batch is judged by its narrowest set
    from contactart_data.model.data import check_contact_radius
    check_contact_radius({"contact_exact": torch.tensor([0.03, 0.03])}, 0.02)
    check_contact_radius({"contact_exact": torch.tensor([0.01])}, None)
    with pytest.raises(ContactArtError, match=r"beyond the 0.01 m"):
        check_contact_radius({"contact_exact": torch.tensor([0.03, 0.01])}, 0.02)
