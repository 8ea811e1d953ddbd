"""Checkpoints: one folder per saved step, beside a `last` link (LeRobot's layout).

    runs/<name>/<category>/
        step-000250/  model.pt (weights, canonical boxes), train_state.pt (optimiser, step), config.yaml,
                      meta.json (dataset, snapshot, split, label set, hand model, version, commit, val metrics)
        last -> step-000250

A folder is written as `step-N.partial-PID` and renamed when complete, and `last` is replaced atomically, so a
SIGKILL at any point leaves `last` naming a whole checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import torch
import yaml

from contactart_data.conventions.slots import slot_names
from contactart_data.errors import ContactArtError
from contactart_data.model.config import ModelConfig, config_from_dict
from contactart_data.model.discriminator import BoxDiscriminator
from contactart_data.model.estimator import PartPoseNet, build_net

LAST = "last"


class CheckpointError(ContactArtError):
    """A checkpoint is missing, incomplete, or does not fit the data or code it is used with."""


def git_commit() -> str | None:
    """The commit of the source tree this package runs from, with `+dirty` for local changes; None outside git."""
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "")


def save_checkpoint(run_dir: Path, step: int, net: PartPoseNet, mean_box: torch.Tensor,
                    optimizer: torch.optim.Optimizer | None, config: ModelConfig, meta: dict[str, Any],
                    disc: torch.nn.Module | None = None, optimizer_disc: torch.optim.Optimizer | None = None
                    ) -> Path:
    """Write step-<step>/ under run_dir and point `last` at it; returns the folder. The discriminator, when
    trained, is saved beside the estimator (model.pt key `disc`)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:06d}"
    final = run_dir / name
    tmp = run_dir / f"{name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    weights = {"net": {k: v.cpu() for k, v in net.state_dict().items()}, "mean_box": mean_box.cpu(),
               "num_slots": net.num_slots}
    if disc is not None:
        weights["disc"] = {k: v.cpu() for k, v in disc.state_dict().items()}
    torch.save(weights, tmp / "model.pt")
    if optimizer is not None:
        state = {"optimizer": optimizer.state_dict(), "step": step}
        if optimizer_disc is not None:
            state["optimizer_disc"] = optimizer_disc.state_dict()
        torch.save(state, tmp / "train_state.pt")
    (tmp / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
    (tmp / "meta.json").write_text(json.dumps({**meta, "step": step}, indent=1, default=str) + "\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = run_dir / f".{LAST}.{os.getpid()}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    link_tmp.symlink_to(name)
    os.replace(link_tmp, run_dir / LAST)
    return final


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint folder from a checkpoint folder, or a run folder holding `last`."""
    p = Path(path)
    if (p / LAST).exists():
        p = (p / LAST).resolve()
    if not (p / "model.pt").is_file() or not (p / "meta.json").is_file():
        raise CheckpointError(f"no checkpoint at {path} (want a step-N folder with model.pt and meta.json, or a "
                              f"run folder with a `{LAST}` link)")
    return p


def load_checkpoint(path: str | os.PathLike) -> tuple[PartPoseNet, torch.Tensor, ModelConfig, dict[str, Any]]:
    """(net in eval mode, canonical NOCS boxes (P, 8, 3), config, meta) of a checkpoint folder or run folder."""
    p = resolve_checkpoint(path)
    meta = json.loads((p / "meta.json").read_text())
    config = config_from_dict(yaml.safe_load((p / "config.yaml").read_text()))
    category = meta.get("category")
    if category not in config.data.categories:
        raise CheckpointError(f"{p}: meta.json names category {category!r}, not in its config")
    if list(slot_names(category)) != list(meta.get("slots", [])):
        raise CheckpointError(f"{p}: trained on {category} slots {meta.get('slots')}, but this package's slots are "
                              f"{list(slot_names(category))}; retrain")
    state = torch.load(p / "model.pt", map_location="cpu", weights_only=True)
    net = build_net(config, int(state["num_slots"]))
    try:
        net.load_state_dict(state["net"])
    except RuntimeError as exc:
        raise CheckpointError(f"{p}: weights do not fit its config's network ({str(exc).splitlines()[0]})") from None
    net.eval()
    return net, state["mean_box"], config, meta


def load_discriminator(path: str | os.PathLike) -> BoxDiscriminator:
    """The discriminator saved with a checkpoint (trained with adv.weight > 0), frozen, in eval mode."""
    p = resolve_checkpoint(path)
    state = torch.load(p / "model.pt", map_location="cpu", weights_only=True)
    if "disc" not in state:
        raise CheckpointError(f"{p} holds no discriminator: train with --set adv.weight=... (recipes/model/)")
    config = config_from_dict(yaml.safe_load((p / "config.yaml").read_text()))
    disc = BoxDiscriminator(int(state["num_slots"]), config.adv.hidden, config.adv.frame,
                            config.adv.spectral_norm)
    disc.load_state_dict(state["disc"])
    disc.eval()
    for q in disc.parameters():
        q.requires_grad_(False)
    return disc


def find_checkpoints(path: str | os.PathLike) -> list[Path]:
    """Checkpoint folders under `path`: itself, its `last`, or the `last` of each category folder in it."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"no checkpoint at {path}: no such file or folder")
    if (p / "model.pt").is_file() or (p / LAST).exists():
        return [resolve_checkpoint(p)]
    found = [resolve_checkpoint(d) for d in sorted(p.iterdir()) if (d / LAST).exists()]
    if not found:
        raise CheckpointError(f"no checkpoint at {path} (no model.pt, no `{LAST}` link, no category folders)")
    return found

