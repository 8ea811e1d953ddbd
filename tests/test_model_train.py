"""The model package end to end on a small real store: overfitting, checkpoints, resume after SIGKILL, the
`contactart train` / `contactart eval` CLI, the oracle row and the refusals.

Store: laptop instances 0-3 (split 2/1/1 by the stored rule), one episode each at 5 fps, one 160x120 view with
D415 stereo at 424, point clouds of 256 points from clean and stereo depth; tagged `raw` before labelling
and `v1` after. A tiny network (two set abstractions) keeps every training run to seconds.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from click.testing import CliRunner
from store_fixtures import set_stored_hand_model

from contactart_data.cli import main
from contactart_data.label import LabelOptions, label_contacts
from contactart_data.model.checkpoint import load_checkpoint
from contactart_data.model.config import ModelConfig, load_config
from contactart_data.model.data import load_samples
from contactart_data.model.estimator import build_net, pose_loss, predict
from contactart_data.model.evaluate import evaluate, evaluate_oracle
from contactart_data.model.train import train
from contactart_data.record.stage import RecordOptions, record_dataset
from contactart_data.render.stage import RenderOptions, render_dataset
from contactart_data.store import Dataset

REPO = Path(__file__).resolve().parents[1]
POINTS = 256
TINY = {"sa": [[64, 0.08, 8, [16, 16, 32]], [None, 0.0, 0, [32, 64]]], "fp": [[64, 32], [32, 32]],
        "head_hidden": 32, "rot_hidden": 32}


@pytest.fixture(scope="module")
def store(tmp_path_factory, renderer):
    path = tmp_path_factory.mktemp("model") / "ds"
    record_dataset(path, "laptop", RecordOptions(episodes_per_instance=1, fps=5.0), instances=[0, 1, 2, 3],
                   progress=False)
    render_dataset(path, RenderOptions(views=1, width=160, height=120, stereo_width=424), progress=False)
    Dataset.open(path).tag("raw")
    label_contacts(path, LabelOptions(points=POINTS, depth="both"), progress=False)
    Dataset.open(path).tag("v1")
    return path


def _config(tmp_path: Path, store: Path, method: str = "contactart", **train) -> Path:
    cfg = {"name": f"tiny-{method}", "method": method, "runs_dir": str(tmp_path / "runs"),
           "data": {"dataset": str(store), "version": "v1", "categories": ["laptop"], "points": POINTS,
                    "val_samples": 16},
           "net": TINY,
           "train": {"steps": 6, "batch_size": 4, "eval_every": 3, "checkpoint_every": 2, "threads": 1, **train}}
    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / f"{method}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_shipped_configs_load_and_share_the_budget():
    est = load_config(REPO / "recipes/model/estimator.yaml")
    base = load_config(REPO / "recipes/model/ancsh.yaml")
    assert est.method == "contactart" and base.method == "ancsh"
    # the baseline gets the estimator's data, network and budget
    assert est.data == base.data and est.net == base.net and est.train == base.train
    # so do the contact prior and its baselines (one --set away from it)
    con = load_config(REPO / "recipes/model/contact.yaml")
    assert con.contact.head == "diffusion" and con.hand.chamfer == "two_way"
    assert con.data == est.data and con.net == est.net and con.train == est.train and con.loss == est.loss
    # the recipe's TTA (chosen on val) is the package default, so the contact prior adapts the same way
    assert est.tta == con.tta == ModelConfig().tta and est.tta.unit == "sequence"
    for head in ("affine", "regression"):
        other = load_config(REPO / "recipes/model/contact.yaml", [f"contact.head={head}"])
        assert other.contact.head == head and other.train == con.train and other.data == con.data


def test_overfits_8_samples(store):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = _load(store)
    s = load_samples(str(store), "laptop", "train", version="v1", points=POINTS)
    b = s.batch(torch.linspace(0, len(s) - 1, 8).round().long())
    net = build_net(cfg, 2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(120):
        out = net(b["points"])
        loss, parts = pose_loss(out, b, cfg.loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(parts["total"])
    assert min(losses[-5:]) < losses[0] / 10, (losses[0], losses[-5:])


def test_batched_rotate_up_equals_the_loaders_per_sample(store):
    """`Samples.batch(rotate_up=...)` turns a whole batch at once (`turn_about_up`): every key equals the
    loaders' `RotateUp` applied to each sample alone with the same generator (to float32 rounding), and the
    same seed gives the same batch bit for bit."""
    import numpy as np

    from contactart_data.conventions.seeds import stable_rng
    from contactart_data.loaders import RotateUp

    s = load_samples(str(store), "laptop", "train", version="v1", points=POINTS)
    idx = torch.linspace(0, len(s) - 1, 12).round().long()  # frames of several episodes
    got = s.batch(idx, rotate_up=np.pi, seed=(7, 3))
    plain = s.batch(idx)
    assert not torch.allclose(got["points"], plain["points"])  # it did turn
    for i in range(len(idx)):
        one = {k: v[i].numpy().copy() for k, v in plain.items()}
        one["_hand_model"] = s.dataset["hand_model"]
        want = RotateUp(np.pi)(one, stable_rng(7, 3, i))
        for k, v in got.items():
            assert v[i].shape == want[k].shape and v.dtype == plain[k].dtype, k
            assert np.allclose(v[i].numpy(), want[k], atol=2e-6, rtol=1e-6), k
    again = s.batch(idx, rotate_up=np.pi, seed=(7, 3))
    assert all(torch.equal(got[k], again[k]) for k in got)


def _load(store: Path):
    from contactart_data.model.config import config_from_dict

    return config_from_dict({"data": {"dataset": str(store), "points": POINTS, "categories": ["laptop"]},
                             "net": TINY})


def test_train_checkpoint_round_trip_and_determinism(store, tmp_path):
    cfg = load_config(_config(tmp_path, store))
    ckpt = train(cfg, progress=False, log=lambda s: None)["laptop"]
    assert ckpt.name == "step-000006" and (ckpt.parent / "last").resolve() == ckpt
    meta = json.loads((ckpt / "meta.json").read_text())
    assert meta["dataset"]["snapshot_id"] == Dataset.open(store, at="v1").snapshot_id
    assert meta["dataset"]["split"] == "train" and meta["dataset"]["label_set"] == "pc_v*_stereo_n256_t5mm"
    assert meta["dataset"]["hand_model"] and meta["package_version"] and meta["val"]["pairs"] > 0
    assert meta["slots"] == ["base", "lid"] and meta["train_instances"] and meta["val_instances"]
    assert yaml.safe_load((ckpt / "config.yaml").read_text())["data"]["points"] == POINTS
    net, mean_box, cfg2, _ = load_checkpoint(ckpt.parent)
    s = load_samples(str(store), "laptop", "test", version="v1", points=POINTS)
    x = s.tensors["points"][:5]
    a = predict(net, x, mean_box, cfg2)
    net2, mean_box2, _, _ = load_checkpoint(ckpt)
    b = predict(net2, x, mean_box2, cfg2)
    for k in ("rot", "scale", "trans", "boxes"):
        assert torch.equal(a[k], b[k]), k
    # the same config trains the same weights
    other = load_config(_config(tmp_path / "again", store))
    ckpt2 = train(other, progress=False, log=lambda s: None)["laptop"]
    w1 = torch.load(ckpt / "model.pt", weights_only=True)["net"]
    w2 = torch.load(ckpt2 / "model.pt", weights_only=True)["net"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)


def _train_cmd(cfg: Path) -> list[str]:
    return [sys.executable, "-c", "from contactart_data.cli import main; main()", "train", str(cfg), "--no-progress"]


def test_sigkill_then_rerun_resumes_and_ends_with_the_same_weights(store, tmp_path):
    cfg = _config(tmp_path / "killed", store, steps=40, checkpoint_every=2, eval_every=100)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_train_cmd(cfg), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = tmp_path / "killed" / "runs" / "tiny-contactart" / "laptop"
    deadline = time.time() + 240
    while time.time() < deadline and not (run / "step-000004").exists() and proc.poll() is None:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run / "last").exists(), proc.stdout.read()
    killed_at = int(os.readlink(run / "last").split("-")[1])
    assert 4 <= killed_at < 40, "the run finished before the kill; make it longer"
    again = subprocess.run(_train_cmd(cfg), env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"resuming from step {killed_at}" in again.stdout
    assert os.readlink(run / "last") == "step-000040"
    whole = _config(tmp_path / "whole", store, steps=40, checkpoint_every=2, eval_every=100)
    subprocess.run(_train_cmd(whole), env=env, capture_output=True, text=True, timeout=600, check=True)
    w1 = torch.load(run / "last" / "model.pt", weights_only=True)["net"]
    w2 = torch.load(tmp_path / "whole/runs/tiny-contactart/laptop/last/model.pt", weights_only=True)["net"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)


def test_ctrl_c_checkpoints_the_step_it_stopped_at_and_exits_130(store, tmp_path):
    cfg = _config(tmp_path, store, steps=400, checkpoint_every=1000, eval_every=1000)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_train_cmd(cfg), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:            # --no-progress logs every 100 steps
        lines.append(line)
        if "step 100/400" in line:
            proc.send_signal(signal.SIGINT)
            break
    rest = proc.communicate(timeout=300)[0]
    assert proc.returncode == 130, "".join(lines) + rest
    run = tmp_path / "runs" / "tiny-contactart" / "laptop"
    stopped = int(os.readlink(run / "last").split("-")[1])
    assert 100 <= stopped < 400 and f"interrupted at step {stopped}" in rest


def test_cli_train_eval_end_to_end_and_refusals(store, tmp_path):
    runner = CliRunner()
    for method in ("contactart", "ancsh"):
        cfg = _config(tmp_path, store, method)
        r = runner.invoke(main, ["train", str(cfg), "--no-progress"])
        assert r.exit_code == 0, r.output
        run = tmp_path / "runs" / f"tiny-{method}"
        r = runner.invoke(main, ["eval", str(run), str(store), "--at", "v1", "--out", str(tmp_path / method)])
        assert r.exit_code == 0, r.output
        res = json.loads((tmp_path / method / "results.json").read_text())
        assert res["method"] == method and res["split"] == "test" and set(res["categories"]) == {"laptop"}
        lap = res["categories"]["laptop"]
        assert lap["pairs"] > 0 and 0 <= lap["mIoU"] <= 100 and lap["R_err"] >= 0
        assert set(lap["per_slot"]) <= {"base", "lid"}
        md = (tmp_path / method / "results.md").read_text()
        assert "| Average |" in md and "5°5cm" in md
        assert res["Average"]["R_err"] == pytest.approx(lap["R_err"])
    run = tmp_path / "runs" / "tiny-contactart"
    # another category
    r = runner.invoke(main, ["eval", str(run), str(store), "--at", "v1", "--category", "drawer"])
    assert r.exit_code == 2 and "no drawer checkpoint" in r.output and len(r.output.strip().splitlines()) == 1
    # a missing label set names the command that makes it
    r = runner.invoke(main, ["eval", str(run), str(store), "--at", "raw"])
    assert r.exit_code == 2 and "contactart label-contacts" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    # data of another hand model
    other = tmp_path / "other"
    shutil.copytree(store, other)
    set_stored_hand_model(other, {"name": "mano", "kind": "mano", "sha256": "0" * 64})
    r = runner.invoke(main, ["eval", str(run), str(other)])          # main: the replaced identity
    assert r.exit_code == 2 and "hand model" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    # a missing checkpoint
    r = runner.invoke(main, ["eval", str(tmp_path / "nope"), str(store)])
    assert r.exit_code == 2 and "no checkpoint" in r.output
    # a bad config value
    bad = _config(tmp_path, store)
    r = runner.invoke(main, ["train", str(bad), "--set", "data.categories=[chair]"])
    assert r.exit_code == 2 and "unknown category 'chair'" in r.output


def test_training_with_the_discriminator_and_eval_with_tta(store, tmp_path):
    """L = L_pose + lambda_adv L_adv with D's own steps; D saved with the checkpoint; `eval --tta` reports the
    same checkpoint without and with test-time adaptation."""
    cfg = _config(tmp_path, store)
    r = CliRunner().invoke(main, ["train", str(cfg), "--no-progress", "--set", "adv.weight=0.1", "--set",
                                  "name=adv"])
    assert r.exit_code == 0, r.output
    run = tmp_path / "runs" / "adv"
    meta = json.loads((run / "laptop" / "last" / "meta.json").read_text())
    assert meta["loss"]["adv"] > 0 and meta["loss"]["d"] > 0
    r = CliRunner().invoke(main, ["eval", str(run), str(store), "--at", "v1", "--tta", "--set", "tta.steps=1",
                                  "--out", str(tmp_path / "tta")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "tta" / "results.json").read_text())
    w, wo = res["categories_tta"]["laptop"], res["categories"]["laptop"]
    assert w["pairs"] == wo["pairs"] > 0 and w["tta_seconds_per_frame"] > 0
    assert set(w["d_score"]) == {"real", "before", "after"} and all(math.isfinite(v) for v in w["d_score"].values())
    assert "w/ TTA" in (tmp_path / "tta" / "results.md").read_text()
    assert "D's mean score" in (tmp_path / "tta" / "results.md").read_text()
    # a checkpoint without a discriminator is refused for --tta
    plain = tmp_path / "runs" / "tiny-contactart"
    CliRunner().invoke(main, ["train", str(cfg), "--no-progress"])
    r = CliRunner().invoke(main, ["eval", str(plain), str(store), "--at", "v1", "--tta"])
    assert r.exit_code == 2 and "holds no discriminator" in r.output
    # the plug-in check: D trained alone against that frozen estimator; the estimator's weights do not move
    r = CliRunner().invoke(main, ["train", str(cfg), "--no-progress", "--set", f"adv.estimator={plain}",
                                  "--set", "name=plugin"])
    assert r.exit_code == 0, r.output
    est = torch.load(plain / "laptop" / "last" / "model.pt", weights_only=True)
    plug = torch.load(tmp_path / "runs" / "plugin" / "laptop" / "last" / "model.pt", weights_only=True)
    assert all(torch.equal(est["net"][k], plug["net"][k]) for k in est["net"]) and "disc" in plug
    r = CliRunner().invoke(main, ["eval", str(tmp_path / "runs" / "plugin"), str(store), "--at", "v1", "--tta",
                                  "--set", "tta.steps=1", "--out", str(tmp_path / "plug")])
    assert r.exit_code == 0, r.output
    # a spectrally normalised D trains, is saved and is loaded back for TTA
    r = CliRunner().invoke(main, ["train", str(cfg), "--no-progress", "--set", "adv.weight=0.1", "--set",
                                  "adv.spectral_norm=true", "--set", "name=sn"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["eval", str(tmp_path / "runs" / "sn"), str(store), "--at", "v1", "--tta",
                                  "--set", "tta.steps=1", "--out", str(tmp_path / "sn-eval")])
    assert r.exit_code == 0, r.output
    assert "parametrizations" in " ".join(torch.load(tmp_path / "runs" / "sn" / "laptop" / "last" / "model.pt",
                                                     weights_only=True)["disc"])


def test_oracle_is_exact_on_clean_depth(store):
    """GT segmentation, NOCS, rotation and NOCS box through the estimator's pose recovery and metrics: on
    clean depth every visible part is recovered (5°5cm 100%, IoU ~1), so the recovery and the metrics agree."""
    s = load_samples(str(store), "laptop", "all", version="v1", depth="clean", points=POINTS)
    r = evaluate_oracle(s)
    assert r["pairs"] > 20
    assert r["5deg5cm"] == 100.0 and r["R_err"] < 0.05 and r["T_err"] < 0.01 and r["mIoU"] > 99.9
    res = evaluate("oracle", store, split="all", at="v1", depth="clean", points=POINTS)
    assert res["categories"]["laptop"]["mIoU"] > 99.9 and res["method"] == "oracle"
    # RANSAC recovery through the CLI's --set, on stereo depth: written, one row per category
    r = CliRunner().invoke(main, ["eval", "oracle", str(store), "--at", "v1", "--split", "all", "--points",
                                  str(POINTS), "--set", "pose.recovery=ransac", "--out", str(store.parent / "o")])
    assert r.exit_code == 0, r.output
    out = json.loads((store.parent / "o" / "results.json").read_text())
    assert out["overrides"] == ["pose.recovery=ransac"] and out["categories"]["laptop"]["pairs"] > 20
    r = CliRunner().invoke(main, ["eval", "oracle", str(store), "--set", "data.points=3"])
    assert r.exit_code == 2 and "evaluation overrides only pose.*, tta.*, hand.*" in r.output
    r = CliRunner().invoke(main, ["eval", "oracle", str(store), "--set", "pose.rotation=flipped"])
    assert r.exit_code == 2 and "pose.rotation must be one of head, nocs_gated" in r.output, r.output


def test_training_with_a_contact_head_and_eval_with_hands(store, tmp_path):
    """L = L_pose + lambda_diff L_diff (paper Eq 8); `eval --hands` writes the contact map's scores and the
    hand table: the initial hand's MPJPE is calibrated to hand.init_mpjpe, every column is there, and two runs
    give the same numbers (seeded noise, sampling and refinement)."""
    cfg = _config(tmp_path, store)
    r = CliRunner().invoke(main, ["train", str(cfg), "--no-progress", "--set", "contact.head=diffusion",
                                  "--set", "contact.hidden=16", "--set", "contact.layers=1", "--set", "name=dm"])
    assert r.exit_code == 0, r.output
    run = tmp_path / "runs" / "dm"
    meta = json.loads((run / "laptop" / "last" / "meta.json").read_text())
    assert meta["loss"]["diff"] > 0 and "contact" in meta["val"]
    outs = []
    for k in range(2):
        r = CliRunner().invoke(main, ["eval", str(run), str(store), "--at", "v1", "--split", "all", "--hands",
                                      "--set", "hand.iters=5", "--out", str(tmp_path / f"h{k}")])
        assert r.exit_code == 0, r.output
        outs.append(json.loads((tmp_path / f"h{k}" / "results.json").read_text()))
    lap = outs[0]["categories"]["laptop"]
    c = lap["contact"]
    assert set(c) >= {"precision", "recall", "F1", "IoU"} and c["true_points"] > 0
    h = lap["hands"]
    assert h["contact_frames"] > 0
    cols = h["settings"]["noisy_gt"]["columns"]
    assert list(cols) == ["init", "closest", "predicted", "gt_contacts"]
    assert cols["init"]["contact"]["MPJPE"] == pytest.approx(64.3, abs=0.1)
    assert all(cols[k]["contact"]["MPJPE"] > 0 for k in cols)
    assert _timeless(outs[0]["categories"]) == _timeless(outs[1]["categories"])
    md = (tmp_path / "h0" / "results.md").read_text()
    assert "Contact map" in md and "| laptop | MPJPE |" in md
    # hand.w_free reaches every refined column (the object points outside its C), and nothing else
    r = CliRunner().invoke(main, ["eval", str(run), str(store), "--at", "v1", "--split", "all", "--hands",
                                  "--set", "hand.iters=5", "--set", "hand.inits=[noisy_gt]", "--set", "hand.margin=0.02",
                                  "--set", "hand.w_free=100", "--out", str(tmp_path / "hf")])
    assert r.exit_code == 0, r.output
    free = json.loads((tmp_path / "hf" / "results.json").read_text())["categories"]["laptop"]["hands"]
    fcols = free["settings"]["noisy_gt"]["columns"]
    assert fcols["init"]["contact"] == cols["init"]["contact"]
    refined = [k for k in cols if k != "init" and cols[k]["contact"] != cols["init"]["contact"]]
    assert "gt_contacts" in refined, refined    # (this tiny model's segmentation and head may find no contact)
    assert all(fcols[k]["contact"]["MPJPE"] != cols[k]["contact"]["MPJPE"] for k in refined), (refined, fcols)
    # a structural contact setting cannot be changed at evaluation
    r = CliRunner().invoke(main, ["eval", str(run), str(store), "--set", "contact.hidden=8"])
    assert r.exit_code == 2 and "contact sampling settings" in r.output


def _timeless(x):
    """x without its wall-time entries (seconds, seconds_per_frame)."""
    if isinstance(x, dict):
        return {k: _timeless(v) for k, v in x.items() if not k.startswith("seconds")}
    return x


def test_refinement_with_true_contacts_lowers_the_hand_error(store):
    """With C = the true contact points of each frame, the refinement moves the noisy initial hand towards the
    truth: the mean MPJPE over the frames with contacts falls by >= 10%, and MPJPE falls on >= 60% of those
    frames (not on every one, as issue 16 asks: on train5-laptop val with exact contact distances it falls on
    82% of the frames with contacts, and no objective tried reaches all; docs/model.md, docs/results.md)."""
    from contactart_data.hand.layer import HandLayer
    from contactart_data.hand.resolve import load_hand_model_for
    from contactart_data.model.config import HandConfig
    from contactart_data.model.data import true_contacts
    from contactart_data.model.hand_eval import _points_where
    from contactart_data.model.hand_refine import calibrate_noise, hand_errors, noisy_hands, refine_hands

    s = load_samples(str(store), "laptop", "all", version="v1", points=POINTS)
    t = s.tensors
    hc = HandConfig()
    layer = HandLayer(load_hand_model_for(s.dataset["hand_model"]))
    c_true = true_contacts(t, 0.02)
    idx = torch.nonzero(c_true.any(-1))[:, 0]
    assert len(idx) >= 20, "too few frames with contacts to test on"
    keys = list(zip(s.ids["episode_id"], s.ids["view"], s.ids["frame"], strict=True))
    gp, gs, gt = (t[k].double().numpy() for k in ("hand_pose", "hand_shape", "hand_trans"))
    p0, t0 = noisy_hands(gp, gt, keys, hc, calibrate_noise(layer, gp, gs, gt, keys, hc))
    p0, t0 = torch.from_numpy(p0).float()[idx], torch.from_numpy(t0).float()[idx]
    sh = t["hand_shape"][idx]
    args = (sh, t["hand_pose"][idx], t["hand_trans"][idx], sh)
    before = hand_errors(layer, p0, t0, *args)["MPJPE"]
    c, m = _points_where(t["points"][idx], c_true[idx])
    pose, trans = refine_hands(layer, p0, sh, t0, c, m, hc)
    after = hand_errors(layer, pose, trans, *args)["MPJPE"]
    assert after.mean() < 0.9 * before.mean(), (before.mean(), after.mean())
    assert (after < before).mean() >= 0.6, (after < before).mean()
