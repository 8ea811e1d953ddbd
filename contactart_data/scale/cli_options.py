"""The `--ray ADDRESS` option every stage verb and `contactart run` share."""

from __future__ import annotations

from collections.abc import Callable

import click

from contactart_data.scale.ray_pipeline import RayOptions

RAY_HELP = ("Run each episode as a Ray task on this cluster: host:port, auto (RAY_ADDRESS, or the cluster "
            "`ray start` made on this machine) or local (a cluster inside this process). docs/scale.md.")


def ray_option(fn: Callable) -> Callable:
    """Add `--ray ADDRESS` (parameter `ray_address`) to a click command."""
    return click.option("--ray", "ray_address", metavar="ADDRESS", default=None, help=RAY_HELP)(fn)


def ray_options(address: str | None) -> RayOptions | None:
    """The RayOptions of a `--ray` value, or None (run locally) without one."""
    return None if address is None else RayOptions(address=address).check()
