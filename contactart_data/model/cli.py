"""CLI verbs of the model stage: `contactart train`, `contactart eval`."""

from __future__ import annotations

import click
from rich.console import Console

from contactart_data.model.config import load_config


@click.command("train")
@click.argument("config", type=click.Path())
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config value (YAML), e.g. --set train.steps=500; repeatable.")
@click.option("--category", "categories", multiple=True, help="Train only these categories (repeatable).")
@click.option("--no-progress", is_flag=True, help="Plain log lines instead of a progress bar.")
def train_cmd(config: str, overrides: tuple[str, ...], categories: tuple[str, ...], no_progress: bool) -> None:
    """Train the part-pose estimator (or the ANCSH baseline, or the estimator with a contact head), one model
    per category.

    Checkpoints go to RUNS_DIR/NAME/CATEGORY/step-N/ with a `last` link (config, dataset snapshot, split,
    hand model, package version, git commit and val metrics beside the weights). Re-running the same command
    resumes from `last` after Ctrl-C or a kill, and ends at once for a finished category.

    \b
    Examples:
      contactart train recipes/model/estimator.yaml
      contactart train recipes/model/estimator.yaml --category laptop --set train.steps=500
      contactart train recipes/model/ancsh.yaml --set data.dataset=data/train5 --set name=ancsh-b
      contactart train recipes/model/contact.yaml --category laptop --set contact.head=regression --set name=contact-regression
    """
    from contactart_data.model.train import train

    cfg = load_config(config, list(overrides))
    done = train(cfg, list(categories) or None, progress=not no_progress)
    for cat, path in done.items():
        click.echo(f"{cat}: {path}")


@click.command("eval")
@click.argument("checkpoint", type=click.Path())
@click.argument("dataset", type=click.Path())
@click.option("--split", default="test", show_default=True, type=click.Choice(["train", "val", "test", "all"]))
@click.option("--at", "at", default=None, help="Dataset version: tag, branch or snapshot id (default: main).")
@click.option("--category", "categories", multiple=True, help="Evaluate only these categories (repeatable).")
@click.option("--depth", default=None, type=click.Choice(["stereo", "clean"]),
              help="Depth of the evaluated clouds (default: the checkpoint's training depth; oracle: stereo).")
@click.option("--points", default=None, type=int,
              help="Points per cloud (default: the checkpoint's; oracle: 1024).")
@click.option("--set", "overrides", multiple=True, metavar="pose.KEY=VALUE",
              help="Override pose recovery, TTA, hand refinement or contact sampling settings, e.g. "
                   "--set pose.recovery=ransac or --set contact.threshold=0.1; repeatable.")
@click.option("--tta", is_flag=True,
              help="Also evaluate after test-time adaptation with the checkpoint's discriminator (w/o and w/).")
@click.option("--hands", is_flag=True,
              help="Also evaluate hand refinement (the paper's Table 4): initial hand, Closest, the checkpoint's "
                   "contact head, GT contacts.")
@click.option("--out", default=None, type=click.Path(),
              help="Folder for results.json and results.md (default: CHECKPOINT/eval-SPLIT, or runs/oracle).")
def eval_cmd(checkpoint: str, dataset: str, split: str, at: str | None, categories: tuple[str, ...],
             depth: str | None, points: int | None, overrides: tuple[str, ...], tta: bool, hands: bool,
             out: str | None) -> None:
    """Evaluate checkpoints on unseen instances: per slot and per category R_err (°), T_err (cm, at the part
    centre), 5°5cm, 10°10cm and exact oriented-box mIoU, in the paper's Table 2 layout with an unweighted
    Average row.

    CHECKPOINT is a step folder, a category folder with `last`, a run folder of categories, or the word
    `oracle` (GT segmentation, NOCS, rotation and NOCS box through the same pose recovery and metrics).

    \b
    Examples:
      contactart eval runs/estimator data/train5 --at v1
      contactart eval runs/estimator/laptop/last data/train5 --split val
      contactart eval oracle data/train5 --at v1 --depth clean
      contactart eval runs/estimator data/train5 --split val --set pose.recovery=ransac --out runs/cmp
      contactart eval runs/estimator-adv data/train5 --at v1 --tta --set tta.steps=10
      contactart eval runs/contact data/train5 --at v1 --hands --set contact.threshold=0.1
    """
    from pathlib import Path

    from contactart_data.model.evaluate import evaluate, table_markdown, write_results

    results = evaluate(checkpoint, dataset, split=split, at=at, categories=list(categories) or None, depth=depth,
                       overrides=overrides, points=points, tta=tta, hands=hands, progress=True)
    if out is None:
        out = (Path("runs") / "oracle" / f"eval-{split}-{results['depth'] or 'stereo'}" if checkpoint == "oracle"
               else Path(checkpoint) / f"eval-{split}")
    paths = write_results(results, out)
    Console().print(table_markdown(results), markup=False, highlight=False)
    click.echo(f"wrote {paths[0]} and {paths[1]}")


commands = [train_cmd, eval_cmd]
