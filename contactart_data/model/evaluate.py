"""`contactart eval`: the paper's object-pose metrics per slot and per category, in its Table 2 layout.

Metric definitions: contactart_data/model/metrics.py (and docs/results.md). The oracle (GT segmentation, GT
NOCS, GT rotation and the GT NOCS box through the same `recover_poses` and metrics) checks the recovery and the
metrics: on clean depth it must be exact.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from contactart_data.conventions.overrides import set_dotted
from contactart_data.conventions.seeds import stable_seed
from contactart_data.conventions.slots import slot_names
from contactart_data.errors import ContactArtError
from contactart_data.model.checkpoint import CheckpointError, find_checkpoints, load_checkpoint
from contactart_data.model.config import (
    CONTACT_SAMPLING,
    ConfigError,
    ModelConfig,
    PoseConfig,
    config_from_dict,
)
from contactart_data.model.contact import contact_placement, contact_scores
from contactart_data.model.data import Samples, load_samples, true_contacts, valid_points
from contactart_data.model.estimator import PartPoseNet, predict, recover_poses, slot_members
from contactart_data.model.metrics import MIN_POINTS, TABLE_METRICS, average_row, pair_metrics, summarise

# The paper's Tab 2 (HOI4D, real data; trained on ContactArt unless named), for reference beside ours. Its
# categories are laptop, trashcan, safe and "Cabinet" (drawer); its Average is over those 4.
PAPER_HOI4D = {
    "Ours": {"laptop": (18.65, 52.45, 17.73, 18.91), "trashcan": (2.70, 41.95, 21.43, 30.75),
             "safe": (8.43, 47.96, 16.24, 15.66), "drawer": (1.00, 50.40, 17.84, 22.60),
             "Average": (7.69, 48.19, 18.31, 21.98)},
    "ANCSH": {"laptop": (10.54, 47.8, 24.06, 23.35), "trashcan": (0.0, 38.38, 26.93, 36.72),
              "safe": (1.66, 46.20, 18.63, 17.52), "drawer": (0.50, 49.83, 18.94, 23.33),
              "Average": (3.17, 45.55, 22.14, 25.23)},
    "HOI4D*": {"laptop": (61.95, 65.21, 6.24, 7.68), "trashcan": (22.8, 63.65, 7.05, 7.75),
               "safe": (32.05, 62.31, 5.74, 6.85), "drawer": (22.07, 64.43, 6.46, 6.03),
               "Average": (34.72, 63.90, 6.37, 7.08)},
}


# `--set` keys of the contact head that change only how it samples, not its weights.
SAMPLING_KEYS = tuple(f"contact.{k}=" for k in CONTACT_SAMPLING)
# Config sections that `contactart eval --set` may change: how poses are recovered, the adaptation, the hands.
EVAL_SECTIONS = ("pose.", "tta.", "hand.")


def slot_point_counts(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, P): the points of each slot among the first n_valid (the rest repeat them)."""
    return slot_members(batch["seg_slot"], batch["slot_valid"].shape[1], batch["n_valid"]).sum(-1)


def true_slot_mask(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, P) bool: the slots D judges in the ground truth, the instance's slots seen in >= MIN_POINTS of the
    valid points (its training mask; the true boxes' score in `eval --tta`)."""
    return batch["slot_valid"] & (slot_point_counts(batch) >= MIN_POINTS)


def evaluated_pairs(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, P) bool: the (frame, slot) pairs the metrics score, the visible slots seen in >= MIN_POINTS points."""
    return batch["slot_valid"] & batch["slot_visible"] & (slot_point_counts(batch) >= MIN_POINTS)


def _pairs(res: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """Per-(frame, slot) errors of the `evaluated_pairs`, with the slot index of each pair; `few_points` counts
    the visible slots left out."""
    visible = batch["slot_valid"] & batch["slot_visible"]
    m = evaluated_pairs(batch)
    d = lambda x: x[m].double().numpy()  # noqa: E731
    out = pair_metrics(d(res["rot"]), d(res["center"]), d(res["boxes"]), d(batch["part_rot"]),
                       d(batch["part_center"]), d(batch["boxes"]))
    out["slot"] = torch.nonzero(m)[:, 1].numpy()
    out["few_points"] = np.array([int((visible & ~m).sum())])
    return out


def _concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def _report(category: str, pairs: dict[str, np.ndarray], seg_acc: float | None) -> dict[str, Any]:
    names = slot_names(category)
    few = int(pairs.pop("few_points").sum())
    per_slot = {names[k]: summarise({key: v[pairs["slot"] == k] for key, v in pairs.items()})
                for k in range(len(names)) if (pairs["slot"] == k).any()}
    out = {"category": category, **summarise(pairs), "few_points": few, "per_slot": per_slot}
    if seg_acc is not None:
        out["seg_acc"] = seg_acc
    return out


def evaluate_samples(net: PartPoseNet, mean_box: torch.Tensor, config: ModelConfig, samples: Samples,
                     batch_size: int = 32, keep: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """Metrics of a model on held-in-memory samples of one category (the val pass of training uses this). With a
    contact head, also the contact map's precision, recall, F1 and IoU (`contact`). `keep`, when given, receives
    the per-sample outputs the hand evaluation reuses: `contact_map` (S, N) in [0, 1] and `seg` (S, N)."""
    was_training = net.training
    net.eval()
    gen = torch.Generator().manual_seed(stable_seed("ransac", config.train.seed))
    gen_c = torch.Generator().manual_seed(stable_seed("contact-sample", config.train.seed))
    device = next(net.parameters()).device
    chunks, correct, total, maps, segs = [], 0, 0, [], []
    for start in range(0, len(samples), batch_size):
        b = samples.batch(range(start, min(len(samples), start + batch_size)))
        with torch.no_grad():
            out = net(b["points"].to(device))
        res = predict(net, b["points"], mean_box, config, out=out, generator=gen)
        chunks.append(_pairs(res, b))
        correct += int((res["seg"] == b["seg_slot"]).sum())
        total += b["seg_slot"].numel()
        segs.append(res["seg"])
        if net.contact is not None:
            maps.append(net.contact.sample(out["point_feat"], gen_c).cpu())
    net.train(was_training)
    if keep is not None:
        keep["seg"] = torch.cat(segs)
    report = _report(samples.category, _concat(chunks), correct / max(total, 1))
    if maps:
        contact_map = torch.cat(maps)
        t = samples.tensors
        valid = valid_points(t)
        pred, true = contact_map > config.contact.threshold, true_contacts(t, config.contact.radius)
        report["contact"] = contact_scores(pred, true, valid)
        report["contact"]["placement"] = contact_placement(pred & valid, true & valid, t["points"], t["seg_slot"],
                                                               config.contact.radius or 0.02)
        if keep is not None:
            keep["contact_map"] = contact_map
    return report


def evaluate_samples_tta(net: PartPoseNet, disc: Any, mean_box: torch.Tensor, config: ModelConfig,
                         samples: Samples, batch_size: int = 32) -> dict[str, Any]:
    """`evaluate_samples` after test-time adaptation (model/tta.py): units of one frame, or of an episode-view's
    frames (`tta.unit`); only the points and n_valid reach the adaptation. Adds seconds per frame."""
    from contactart_data.model.tta import INPUT_KEYS, tta_predict

    gen = torch.Generator().manual_seed(stable_seed("ransac", config.train.seed))
    if config.tta.unit == "frame":
        groups = [list(range(i, min(len(samples), i + batch_size))) for i in range(0, len(samples), batch_size)]
    else:
        keys: dict[tuple, list[int]] = {}
        for i, (e, v) in enumerate(zip(samples.ids["episode_id"], samples.ids["view"], strict=True)):
            keys.setdefault((e, v), []).append(i)
        groups = list(keys.values())
    chunks, started = [], time.time()
    scores: dict[str, list[float]] = {}
    real = []
    for g in groups:
        b = samples.batch(g)
        inputs = {k: b[k] for k in INPUT_KEYS}
        units = None if config.tta.unit == "frame" else [list(range(len(g)))]
        res = tta_predict(net, disc, inputs, mean_box, config, units=units, generator=gen, scores=scores)
        chunks.append(_pairs(res, b))
        with torch.no_grad():     # the evaluation's own ground truth: what D scores as real (its training target 1)
            real += disc.eval()(b["boxes"], true_slot_mask(b)).tolist()
    seconds = (time.time() - started - scores.get("seconds", 0.0)) / max(len(samples), 1)
    out = _report(samples.category, _concat(chunks), None)
    out["tta_seconds_per_frame"] = seconds    # the adaptation and prediction, without the D-score passes
    # D's mean score (Eq 2's targets: 1 ground truth, 0 estimated): of the true boxes, and of the estimates
    # before and after TTA. Real near 1 and estimates near 0 that TTA cannot lift: D saturated; estimates
    # lifted near 1 with no better metrics: TTA fooled D.
    out["d_score"] = {"real": float(np.mean(real)), "before": float(np.mean(scores["before"])),
                      "after": float(np.mean(scores["after"]))}
    return out


def evaluate_oracle(samples: Samples, pose: PoseConfig | None = None) -> dict[str, Any]:
    """GT segmentation (one-hot weights), GT NOCS, GT rotation and GT NOCS box through `recover_poses` with
    the estimator's s, T recovery (`pose`, default the config default)."""
    pose = pose or PoseConfig()
    t = samples.tensors
    p = t["slot_valid"].shape[1]
    w = slot_members(t["seg_slot"], p).double()
    nocs = t["nocs"].double().unsqueeze(1).expand(-1, p, -1, -1)
    res = recover_poses(t["points"].double(), nocs, w, t["part_rot"].double(), t["nocs_box"].double(), pose,
                        torch.Generator().manual_seed(stable_seed("ransac", 0)))
    return _report(samples.category, _pairs(res, t), 1.0)


def evaluate(checkpoint: str | os.PathLike, dataset: str | os.PathLike, split: str = "test",
             at: str | None = None, categories: list[str] | None = None, depth: str | None = None,
             overrides: list[str] | tuple[str, ...] = (), points: int | None = None, tta: bool = False,
             hands: bool = False, progress: bool = False) -> dict[str, Any]:
    """Evaluate the checkpoint(s) at `checkpoint` (a step folder, a category run folder or a run folder of
    categories; or the word `oracle`) on `split` of `dataset` at version `at`. Returns the results mapping that
    `write_results` writes. `overrides` (`pose.key=value`) change how poses are recovered from the network's
    outputs (recovery, canonical box), e.g. to compare choices on val; `tta.*` ones the adaptation. With `tta`,
    each checkpoint is also evaluated after test-time adaptation with its discriminator (`categories_tta`,
    `Average_tta`: the paper's Table 7 compares the two). With `hands`, each category also gets the hand
    evaluation of the paper's Table 4 (model/hand_eval.py) under `hands`; a checkpoint with a contact head
    always gets its contact map's precision, recall, F1 and IoU under `contact`."""
    started = time.time()
    for a in overrides:
        if not a.startswith(EVAL_SECTIONS + SAMPLING_KEYS):
            raise ContactArtError(f"--set {a!r}: evaluation overrides only pose.*, tta.*, hand.* and the contact "
                                  f"sampling settings ({', '.join(k.rstrip('=') for k in SAMPLING_KEYS)})")
    # A bad pose/tta/hand value is refused before any data is read; the contact sampling keys are checked against
    # each checkpoint's own diffusion steps below.
    _with(ModelConfig(), [a for a in overrides if a.startswith(EVAL_SECTIONS)])
    per_cat: dict[str, Any] = {}
    per_cat_tta: dict[str, Any] = {}
    sources: dict[str, Any] = {}
    if str(checkpoint) == "oracle":
        from contactart_data.loaders import PointCloudDataset

        index = PointCloudDataset(dataset, split="all", version=at, depth=depth or "stereo",
                                  points=points or 1024).index
        cats = categories or sorted({e.category for e in index.episodes})
        for c in cats:
            try:
                s = load_samples(str(dataset), c, split, version=at, depth=depth or "stereo",
                                 points=points or 1024, progress=progress)
            except ContactArtError as exc:
                if "no " + c + " samples" in str(exc):
                    continue
                raise
            per_cat[c] = evaluate_oracle(s, _with(ModelConfig(), overrides).pose)
            sources[c] = {"method": "oracle", "snapshot_id": s.dataset["snapshot_id"]}
        method = "oracle"
        snapshot = next(iter(sources.values()))["snapshot_id"] if sources else None
    else:
        found = find_checkpoints(checkpoint)
        loaded = [(p, net, box, _with(cfg, overrides), meta)
                  for p in found for net, box, cfg, meta in [load_checkpoint(p)]]
        if categories:
            for c in categories:
                if c not in {m["category"] for *_, m in loaded}:
                    raise CheckpointError(f"{checkpoint} holds no {c} checkpoint (has "
                                          f"{', '.join(m['category'] for *_, m in loaded)}); a model is per category")
            loaded = [x for x in loaded if x[-1]["category"] in categories]
        methods = {cfg.method for _, _, _, cfg, _ in loaded}
        method = methods.pop() if len(methods) == 1 else "mixed"
        snapshot = None
        for path, net, mean_box, cfg, meta in loaded:
            c = meta["category"]
            d = depth or cfg.data.depth
            if points is not None and points != cfg.data.points:
                raise CheckpointError(f"{path} was trained on {cfg.data.points}-point clouds, not {points}")
            s = load_samples(str(dataset), c, split, version=at, depth=d, points=cfg.data.points,
                             threshold=cfg.data.threshold, progress=progress)
            _check_fits(path, meta, s)
            if net.contact is not None:
                net.contact.config = cfg.contact          # sampling overrides (the structure is the checkpoint's)
            keep: dict[str, torch.Tensor] = {}
            per_cat[c] = evaluate_samples(net.to(cfg.device()), mean_box, cfg, s, keep=keep)
            if hands:
                from contactart_data.model.hand_eval import evaluate_hands

                per_cat[c]["hands"] = evaluate_hands(s, cfg, keep["seg"], keep.get("contact_map"))
            if tta:
                from contactart_data.model.checkpoint import load_discriminator

                per_cat_tta[c] = evaluate_samples_tta(net.cpu(), load_discriminator(path), mean_box, cfg, s)
            snapshot = s.dataset["snapshot_id"]
            sources[c] = {"checkpoint": str(path), "method": cfg.method, "step": meta.get("step"),
                          "trained_on": {k: meta["dataset"].get(k) for k in ("path", "snapshot_id", "split")}}
    if not per_cat:
        raise ContactArtError(f"nothing to evaluate: no {split} samples of the requested categories in {dataset}")
    out = {"method": method, "overrides": list(overrides), "dataset": str(dataset), "version": at,
           "snapshot_id": snapshot, "split": split, "depth": depth, "categories": per_cat,
           "Average": average_row(per_cat), "sources": sources}
    if tta:
        out["categories_tta"], out["Average_tta"] = per_cat_tta, average_row(per_cat_tta)
    out["seconds"] = round(time.time() - started, 1)
    return out


def _with(config: ModelConfig, overrides: list[str] | tuple[str, ...]) -> ModelConfig:
    if not overrides:
        return config
    d = config.to_dict()
    for a in overrides:
        set_dotted(d, a, ConfigError)
    return config_from_dict(d)


def _check_fits(path: Path, meta: dict[str, Any], samples: Samples) -> None:
    """Refuse data a checkpoint cannot be evaluated on: another hand model or slot layout."""
    trained = meta["dataset"].get("hand_model")
    here = samples.dataset.get("hand_model")
    if (trained or {}) != (here or {}):
        raise CheckpointError(f"{path} was trained on data of hand model {_hand_name(trained)}, but "
                              f"{samples.dataset['path']} holds hand model {_hand_name(here)}")
    if list(meta.get("slots", [])) != list(samples.dataset["slots"]):
        raise CheckpointError(f"{path}: slot layout {meta.get('slots')} differs from the data's "
                              f"{samples.dataset['slots']}")


def _hand_name(h: dict | None) -> str:
    if not h:
        return "(none recorded)"
    return str(h.get("name") or h.get("kind") or h)


def table_markdown(results: dict[str, Any], title: str | None = None) -> str:
    """The paper's Tab 2 layout: a row per (category, metric), plus the unweighted Average over categories."""
    lines = [f"**{title or results['method']}** on {results['dataset']} @ {results.get('version') or 'main'} "
             f"({results['split']}, snapshot {str(results.get('snapshot_id'))[:12]})", "",
             "| Category | Metric | value | 10°10cm % | pairs |", "|---|---|---|---|---|"]
    rows = list(results["categories"].items()) + [("Average", results["Average"])]
    for cat, r in rows:
        for i, (key, label, _unit) in enumerate(TABLE_METRICS):
            extra = (f"{r['10deg10cm']:.2f}", str(r["pairs"])) if i == 0 else ("", "")
            lines.append(f"| {cat if i == 0 else ''} | {label} | {r[key]:.2f} | {extra[0]} | {extra[1]} |")
    lines += ["", "Per slot:", "", "| Category | Slot | 5°5cm | mIoU | R_err | T_err | pairs |",
              "|---|---|---|---|---|---|---|"]
    for cat, r in results["categories"].items():
        for slot, v in r.get("per_slot", {}).items():
            lines.append(f"| {cat} | {slot} | {v['5deg5cm']:.2f} | {v['mIoU']:.2f} | {v['R_err']:.2f} | "
                         f"{v['T_err']:.2f} | {v['pairs']} |")
    if "categories_tta" in results:
        lines += ["", "Test-time adaptation (the paper's Table 7 layout; the same checkpoint without and with):", "",
                  "| Category | Metric | w/o TTA | w/ TTA |", "|---|---|---|---|"]
        rows_tta = list(results["categories_tta"].items()) + [("Average", results["Average_tta"])]
        plain = dict(rows)
        for cat, r in rows_tta:
            for i, (key, label, _unit) in enumerate(TABLE_METRICS):
                lines.append(f"| {cat if i == 0 else ''} | {label} | {plain[cat][key]:.2f} | {r[key]:.2f} |")
        per_frame = [r["tta_seconds_per_frame"] for r in results["categories_tta"].values()]
        lines += ["", f"TTA time: {1000 * max(per_frame):.0f} ms per frame at most over the categories."]
        scored = [(c, r["d_score"]) for c, r in results["categories_tta"].items() if "d_score" in r]
        if scored:
            lines += ["", "D's mean score (1: looks like ground truth, 0: looks estimated):", "",
                      "| Category | true boxes | estimates w/o TTA | w/ TTA |", "|---|---|---|---|"]
            lines += [f"| {c} | {d['real']:.3f} | {d['before']:.3f} | {d['after']:.3f} |" for c, d in scored]
    lines += _contact_markdown(results)
    return "\n".join(lines) + "\n"


def _contact_markdown(results: dict[str, Any]) -> list[str]:
    """The contact map's scores and the hand table (the paper's Table 4 columns this checkpoint gives)."""
    cats = results["categories"]
    lines: list[str] = []
    if any("contact" in r for r in cats.values()):
        lines += ["", "Contact map, per point over the valid points (%):", "",
                  "| Category | precision | recall | F1 | IoU | true points | predicted points |",
                  "|---|---|---|---|---|---|---|"]
        for cat, r in cats.items():
            if "contact" in r:
                c = r["contact"]
                lines.append(f"| {cat} | {c['precision']:.2f} | {c['recall']:.2f} | {c['F1']:.2f} | {c['IoU']:.2f} | "
                             f"{c['true_points']} | {c['pred_points']} |")
    settings = sorted({k for r in cats.values() for k in r.get("hands", {}).get("settings", {})})
    for init in settings:
        cols = next(r["hands"]["settings"][init]["columns"] for r in cats.values() if "hands" in r)
        names = list(cols)
        lines += ["", f"Hands, initial hand `{init}`, mean over the frames with contacts and an initial hand (mm, "
                      f"camera frame; the paper's Table 4 columns this checkpoint gives):", "",
                  "| Category | Metric | " + " | ".join(names) + " | frames |",
                  "|---" * (len(names) + 3) + "|"]
        for cat, r in cats.items():
            h = r.get("hands", {}).get("settings", {}).get(init)
            if h is None:
                continue
            for i, metric in enumerate(("MPJPE", "MPVPE", "PA-MPJPE")):
                vals = [h["columns"][n]["contact"][metric] for n in names]
                cells = " | ".join("-" if v is None else f"{v:.1f}" for v in vals)
                rate = f", detected {100 * h['detection_rate']:.0f}%" if "detection_rate" in h else ""
                frames = f"{h['frames']} of {r['hands']['frames']}{rate}" if i == 0 else ""
                lines.append(f"| {cat if i == 0 else ''} | {metric} | {cells} | {frames} |")
    return lines


def write_results(results: dict[str, Any], out: str | os.PathLike) -> tuple[Path, Path]:
    """Write results.json and results.md into folder `out` (atomically each)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = out / "results.json", out / "results.md"
    for p, text in zip(paths, (json.dumps(results, indent=1) + "\n", table_markdown(results)), strict=True):
        tmp = p.with_name(p.name + f".partial-{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, p)
    return paths
