"""`contactart hand ...`: inspect the active hand model."""

from __future__ import annotations

import json

import click


@click.group("hand")
def hand() -> None:
    """Hand model tools (stand-in or MANO)."""


@hand.command("info")
@click.option(
    "--mano-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder with MANO_RIGHT.pkl (else $CONTACTART_MANO_DIR, else the stand-in).",
)
@click.option("--side", type=click.Choice(["right", "left"]), default="right", show_default=True)
def info(mano_dir: str | None, side: str) -> None:
    """Print the active hand model's identity and mesh checks as JSON.

    \b
    Examples:
      contactart hand info
      contactart hand info --mano-dir ~/mano
    """
    import numpy as np
    import trimesh

    from contactart_data.hand import hand_model_identity, load_hand_model

    model = load_hand_model("auto", mano_dir, side)
    mesh = trimesh.Trimesh(model.v_template, model.f, process=False)
    wrist = model.J_regressor[0] @ model.v_template
    out = {
        **hand_model_identity(model),
        "vertices": model.num_vertices,
        "faces": int(len(model.f)),
        "watertight": bool(mesh.is_watertight),
        "euler_number": int(mesh.euler_number),
        "wrist_to_middle_tip_m": round(float(np.linalg.norm(model.v_template[model.tip_ids[2]] - wrist)), 4),
    }
    click.echo(json.dumps(out, indent=2))


commands = [hand]
