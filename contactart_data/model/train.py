"""`contactart train`: one model per category, seeded, resumable, validated every `eval_every` steps.

Determinism: the weights start from `torch.manual_seed(seed)`; batch i is a slice of a stream of per-epoch
permutations drawn from (seed, epoch); jitter noise from (seed, step); the learning rate is a function of the
step. Nothing depends on wall time or on how often the run was interrupted, so a resumed run ends with the same
weights as an uninterrupted one (tested), on the same machine and thread count.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from contactart_data._version import __version__
from contactart_data.conventions.seeds import stable_seed
from contactart_data.errors import ContactArtError
from contactart_data.model.checkpoint import LAST, git_commit, save_checkpoint
from contactart_data.model.config import CONTACT_SAMPLING, ModelConfig, config_from_dict
from contactart_data.model.data import (
    Samples,
    check_contact_radius,
    load_samples,
    mean_nocs_box,
    true_contacts,
)
from contactart_data.model.discriminator import BoxDiscriminator, adv_loss, d_loss
from contactart_data.model.estimator import build_net, count_parameters, differentiable_boxes, pose_loss
from contactart_data.model.evaluate import evaluate_samples, true_slot_mask, valid_points


def batch_indices(n: int, batch_size: int, step: int, seed: int) -> torch.Tensor:
    """The sample indices of training step `step` (0-based): a slice of the stream of per-epoch permutations of
    range(n), each drawn from (seed, epoch); a batch may span two epochs."""
    start = step * batch_size
    out, pos = [], start
    while len(out) < batch_size:
        epoch, offset = divmod(pos, n)
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(stable_seed("train-order", seed, epoch)))
        take = perm[offset: offset + batch_size - len(out)]
        out.extend(take.tolist())
        pos += len(take)
    return torch.tensor(out, dtype=torch.long)


def learning_rate(config: ModelConfig, step: int) -> float:
    """Cosine decay from train.lr to train.lr_final over train.steps."""
    t = config.train
    return t.lr_final + 0.5 * (t.lr - t.lr_final) * (1.0 + math.cos(math.pi * min(step, t.steps) / t.steps))


def _resume(run_dir: Path, config: ModelConfig) -> tuple[Path | None, int, dict[str, Any] | None]:
    """The newest checkpoint of run_dir, its step and its training state (optimisers), after checking that it
    was written by this config; (None, 0, None) for a new run."""
    last = run_dir / LAST
    if not last.exists():
        return None, 0, None
    import yaml

    ckpt = last.resolve()
    saved = config_from_dict(yaml.safe_load((ckpt / "config.yaml").read_text()))
    # data.categories only says which categories one command trains; each category's run is the rest.
    mine, theirs = _flat(config.to_dict()), _flat(saved.to_dict())
    mine.pop("data.categories"), theirs.pop("data.categories")
    # evaluation-only settings (the hand refinement, how the contact head samples) do not change a training run
    eval_only = {f"contact.{k}" for k in CONTACT_SAMPLING}
    for d in (mine, theirs):
        for k in [k for k in d if k.startswith("hand.") or k in eval_only]:
            d.pop(k)
    # a setting added to the package after the run started counts only when it is set away from its default
    defaults = _flat(ModelConfig().to_dict())
    for k in set(mine) - set(theirs):
        if mine[k] == defaults.get(k):
            mine.pop(k)
    if mine != theirs:
        diff = [k for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)]
        raise ContactArtError(f"{run_dir} holds a run of another config (differs in {', '.join(diff[:3])}); "
                              f"use another name= or runs_dir=, or delete {run_dir}")
    state = torch.load(ckpt / "train_state.pt", map_location=config.device(), weights_only=True)
    return ckpt, int(state["step"]), state


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def train_category(config: ModelConfig, category: str, *, progress: bool = True,
                   log: Callable[[str], None] = print, stop_after: int | None = None,
                   on_step: Callable[[int], None] | None = None) -> Path:
    """Train (or resume, or find finished) the model of one category; returns its newest checkpoint folder.
    `stop_after` ends the run after that many steps of this call; `on_step(step)` is called after each step
    (benchmarks/model_bench.py times the loop with it)."""
    torch.set_num_threads(config.train.threads)
    run_dir = config.run_dir(category)
    ckpt, step, train_state = _resume(run_dir, config)
    t = config.train
    if ckpt is not None and step >= t.steps:
        log(f"{category}: finished at step {step}: {ckpt}")
        return ckpt
    d = config.data
    train = load_samples(d.dataset, category, d.train_split, version=d.version, depth=d.depth, points=d.points,
                         threshold=d.threshold, progress=progress)
    val = load_samples(d.dataset, category, d.val_split, version=d.version, depth=d.depth, points=d.points,
                       threshold=d.threshold, progress=progress).subset(d.val_samples)
    if config.contact.head != "none":
        for s in (train, val):                          # a radius past the labels' exact range: refused now
            check_contact_radius(s.tensors, config.contact.radius)
    p = train.tensors["slot_valid"].shape[1]
    torch.manual_seed(stable_seed("init", t.seed))
    device = config.device()
    net = build_net(config, p).to(device)
    mean_box = mean_nocs_box(train)
    opt = torch.optim.Adam(net.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    disc, opt_d = None, None
    frozen = config.adv.estimator is not None
    if frozen:                           # the plug-in check: a trained estimator, frozen; only D learns
        from contactart_data.model.checkpoint import load_checkpoint

        net, mean_box, est_cfg, est_meta = load_checkpoint(Path(config.adv.estimator) / category)
        if est_cfg.net != config.net or est_cfg.method != config.method:
            raise ContactArtError(f"adv.estimator {config.adv.estimator}: its net or method differs from this "
                                  f"config's; copy them from its config.yaml")
        net = net.to(device)
        for q in net.parameters():
            q.requires_grad_(False)
    if config.adv.weight > 0 or frozen:
        if config.method != "contactart":
            raise ContactArtError("a discriminator needs method contactart (differentiable boxes)")
        torch.manual_seed(stable_seed("init-disc", t.seed))
        disc = BoxDiscriminator(p, config.adv.hidden, config.adv.frame,
                                config.adv.spectral_norm).to(device)
        opt_d = torch.optim.Adam(disc.parameters(), lr=config.adv.lr, betas=(0.5, 0.999))
    if ckpt is not None:
        state = torch.load(ckpt / "model.pt", map_location=device, weights_only=True)
        net.load_state_dict(state["net"])
        opt.load_state_dict(train_state["optimizer"])
        if disc is not None:
            disc.load_state_dict(state["disc"])
            opt_d.load_state_dict(train_state["optimizer_disc"])
        log(f"{category}: resuming from step {step} ({ckpt.name})")
    meta_base = {"category": category, "slots": train.dataset["slots"], "method": config.method,
                 "dataset": {k: v for k, v in train.dataset.items() if k not in ("instances",)},
                 "train_instances": train.dataset["instances"], "val_instances": val.dataset["instances"],
                 "train_samples": len(train), "parameters": count_parameters(net),
                 "package_version": __version__, "git_commit": git_commit()}
    if frozen:
        meta_base["estimator"] = {"path": str(config.adv.estimator), "step": est_meta.get("step"),
                                  "git_commit": est_meta.get("git_commit")}
    box_on_device = mean_box.to(device)
    net.train(not frozen)
    val_metrics: dict[str, Any] | None = None
    end = t.steps if stop_after is None else min(t.steps, step + stop_after)
    bar = _Bar(progress, category, step, t.steps, log)
    seen, clock = 0, time.time()
    # Ctrl-C ends the run after the step in progress, with a checkpoint there (an interrupt inside the
    # optimiser's update would leave a half-updated state that no checkpoint may hold).
    interrupted: list[bool] = []
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    try:
        while step < end:
            idx = batch_indices(len(train), t.batch_size, step, t.seed)
            batch = train.batch(idx, math.radians(t.rotate_up), ("rotate", t.seed, step))
            if t.jitter > 0:
                g = torch.Generator().manual_seed(stable_seed("jitter", t.seed, step))
                batch["points"] = batch["points"] + t.jitter * torch.randn(batch["points"].shape, generator=g)
            batch = {k: v.to(device) for k, v in batch.items()}
            for group in opt.param_groups:
                group["lr"] = learning_rate(config, step)
            out = net(batch["points"])
            loss, parts = pose_loss(out, batch, config.loss)
            if net.contact is not None and not frozen:    # the contact prior, end to end (paper Eq 8)
                g = torch.Generator().manual_seed(stable_seed("diffusion", t.seed, step))
                target = true_contacts(batch, config.contact.radius)
                l_diff = net.contact.loss(out["point_feat"], target, valid_points(batch), g)
                loss = loss + config.contact.weight * l_diff
                parts["diff" if net.contact.head != "regression" else "bce"] = float(l_diff.detach())
                parts["total"] = float(loss.detach())
            if disc is not None:                          # frozen: no parameter of `out` takes a gradient
                fake = differentiable_boxes(out, batch["points"], box_on_device)
                mask = true_slot_mask(batch)
            if disc is not None and not frozen:
                l_adv = adv_loss(disc(fake, mask))
                loss = loss + config.adv.weight * l_adv
                parts["adv"] = float(l_adv.detach())
                parts["total"] = float(loss.detach())
            if not math.isfinite(parts["total"]):
                raise ContactArtError(f"{category}: the loss is {parts['total']} at step {step}; lower train.lr "
                                      f"(now {t.lr})")
            if not frozen:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            if disc is not None:
                for _ in range(config.adv.d_steps):       # D sees the estimates detached (Eq 2)
                    l_d = d_loss(disc(batch["boxes"], mask), disc(fake.detach(), mask))
                    opt_d.zero_grad(set_to_none=True)
                    l_d.backward()
                    opt_d.step()
                parts["d"] = float(l_d.detach())
            step += 1
            seen += len(idx)
            bar.update(step, parts, seen / max(time.time() - clock, 1e-9))
            if on_step is not None:
                on_step(step)
            last_step = step == end
            if step % t.eval_every == 0 or (last_step and step == t.steps):
                val_metrics = evaluate_samples(net, mean_box, config, val)
                cm = val_metrics.get("contact")
                bar.note(f"{category} step {step}: val 5°5cm {val_metrics['5deg5cm']:.1f}% mIoU "
                         f"{val_metrics['mIoU']:.1f} R_err {val_metrics['R_err']:.2f}° T_err "
                         f"{val_metrics['T_err']:.2f} cm seg {100 * val_metrics['seg_acc']:.1f}%"
                         + (f" contact F1 {cm['F1']:.1f} IoU {cm['IoU']:.1f}" if cm else ""), log)
            if step % t.checkpoint_every == 0 or last_step or interrupted:
                ckpt = save_checkpoint(run_dir, step, net, mean_box, opt, config, disc=disc, optimizer_disc=opt_d,
                                       meta=
                                       {**meta_base, "loss": parts, "val": val_metrics,
                                        "seconds": round(time.time() - clock, 1)})
            if interrupted:
                bar.note(f"{category}: interrupted at step {step}; checkpoint {ckpt.name} written", log)
                raise KeyboardInterrupt
    finally:
        bar.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return ckpt


def train(config: ModelConfig, categories: list[str] | None = None, *, progress: bool = True,
          log: Callable[[str], None] = print) -> dict[str, Path]:
    """Train every category of the config (or `categories`), one after the other."""
    cats = categories or list(config.data.categories)
    for c in cats:
        if c not in config.data.categories:
            raise ContactArtError(f"category {c!r} is not in the config's data.categories "
                                  f"({', '.join(config.data.categories)})")
    return {c: train_category(config, c, progress=progress, log=log) for c in cats}


class _Bar:
    """A rich progress bar with the loss and samples/s, or nothing."""

    def __init__(self, on: bool, category: str, step: int, total: int, log: Callable[[str], None] = print):
        self.progress, self.category, self.total, self.log = None, category, total, log
        if on and os.environ.get("CONTACTART_NO_PROGRESS") != "1":
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            self.progress.start()
            self.task = self.progress.add_task(f"train {category}", total=total, completed=step, info="")

    def update(self, step: int, parts: dict[str, float], rate: float) -> None:
        info = " ".join(f"{k} {v:.3f}" for k, v in parts.items()) + f" | {rate:.1f} samples/s"
        if self.progress is not None:
            self.progress.update(self.task, completed=step, info=info)
        elif step % 100 == 0:
            self.log(f"{self.category} step {step}/{self.total}: {info}")

    def note(self, text: str, log: Callable[[str], None]) -> None:
        if self.progress is not None:
            self.progress.console.print(text)
        else:
            log(text)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


__all__ = ["batch_indices", "learning_rate", "train", "train_category", "Samples"]
