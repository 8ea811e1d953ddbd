"""The `contactart` command: thin click shells over library functions."""

from __future__ import annotations

import importlib
import sys

import click

from contactart_data import __version__
from contactart_data.errors import ContactArtError

# Verb groups that live beside their stage; a verb appears only once its module exists.
_STAGE_COMMANDS: list[tuple[str, str]] = [
    ("contactart_data.store.cli", "commands"),
    ("contactart_data.assets.cli", "commands"),
    ("contactart_data.hand.cli", "commands"),
    ("contactart_data.record.cli", "commands"),
    ("contactart_data.render.cli", "commands"),
    ("contactart_data.label.cli", "commands"),
    ("contactart_data.view.cli", "commands"),
    ("contactart_data.recipe.cli", "commands"),
    ("contactart_data.model.cli", "commands"),
    ("contactart_data.interop.cli", "commands"),
]


def _foreign_error(exc: BaseException) -> str | None:
    """One line for an error raised by a library underneath (the file system, icechunk, zarr) that reached the
    CLI without a message of ours; None for a bug (a traceback is then the useful output)."""
    from contactart_data.store.dataset import storage_failure

    why = storage_failure(exc)
    if why:
        where = f" {exc.filename}" if isinstance(exc, OSError) and exc.filename else ""
        return f"{why}{where}; everything committed is intact (re-run to resume)"
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
    import icechunk

    if isinstance(exc, icechunk.IcechunkError):
        lines = [ln.strip(" x|") for ln in str(exc).splitlines() if ln.strip(" x|")]
        return f"the store refused the operation: {lines[0] if lines else type(exc).__name__}"
    return None


class _Main(click.Group):
    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except ContactArtError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise  # click prints these itself
        except Exception as exc:
            line = _foreign_error(exc)
            if line is None:
                raise
            click.echo(f"error: {line}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted; finished work is committed, re-run the same command to resume", err=True)
            _exit_after_interrupt(130)


def _exit_after_interrupt(code: int) -> None:
    """Exit at once with `code`, skipping the interpreter's finalisation. An interrupt can land mid-frame in a
    native library (SAPIEN's renderer on lavapipe, icechunk's runtime); finalising their objects then aborted
    the process (SIGABRT, return code -6 instead of 130, once in four suite runs of tests/test_run.py,
    2026-12-24). Everything is unwound by now (the stages' `with` blocks committed or rolled back), so only
    what finalisation would have done is done here: flush, stop our worker processes and a Ray we started."""
    import multiprocessing
    import os
    from pathlib import Path

    if Path(sys.argv[0]).name not in ("contactart", "__main__.py"):  # called in-process (click's CliRunner)
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed pipe: nothing more to say
            pass
    for child in multiprocessing.active_children():
        child.terminate()
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
    os._exit(code)


@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="contactart")
@click.option("--endpoint", metavar="URL", default=None,
              help="S3 endpoint for s3:// datasets (sets AWS_ENDPOINT_URL; credentials come from AWS_* variables).")
def main(endpoint: str | None) -> None:
    """Hand-object interaction datasets from SAPIEN: record, render, label, store, load.

    Every DATASET is a folder or an S3 URL (s3://bucket/prefix; docs/scale.md).

    \b
    Examples:
      contactart init data/demo
      contactart info data/demo
      contactart --endpoint http://127.0.0.1:8333 init s3://bucket/demo
      contactart render s3://bucket/demo --ray auto
    """
    if endpoint:
        import os

        os.environ["AWS_ENDPOINT_URL"] = endpoint  # read by store/location.py here and in worker processes


def _register() -> None:
    for module_name, attr in _STAGE_COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
                continue  # the stage is not there: its verbs are not offered
            raise
        for command in getattr(module, attr):
            main.add_command(command)


_register()


if __name__ == "__main__":
    main()
