"""A normal (non-editable) install works: build the wheel, install it into a fresh venv, run the CLI.

The editable checkout hides files that exist only beside the package (e.g. a schema found through
`parents[2]`); a wheel installed elsewhere and run from a directory outside the checkout does not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# What setuptools needs to build the wheel. Built from a copy, so the build leaves no build/ or egg-info in
# the checkout (other processes may be using it).
_SOURCE = ("pyproject.toml", "README.md", "contactart_data")


def _run(
    args: list[str], cwd: Path, env: dict[str, str], timeout: float = 120.0
) -> subprocess.CompletedProcess[str]:
    """Run `args`, failing the test with its output unless it exits 0."""
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """A fresh venv outside the checkout with the built wheel installed; returns (venv bin dir, env).

    The venv reuses this venv's already-installed dependencies through a `.pth` file, so nothing is fetched;
    only contactart_data itself comes from the wheel.
    """
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    src.mkdir()
    for name in _SOURCE:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        elif path.exists():
            shutil.copy2(path, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PIP_NO_INDEX"] = "1"  # offline: everything is local
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    wheels = tmp / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
          str(src)], cwd=tmp, env=env, timeout=180)
    (wheel,) = wheels.glob("contactart_data-*.whl")

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp, env=env)
    bindir = venv / "bin"
    site = Path(_run([str(bindir / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=tmp, env=env).stdout.strip())
    # A .pth line only appends the path: the .pth files inside it (the editable finder) are not run.
    (site / "_contactart_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(bindir / "python"), "install", "--no-deps", "-q",
          str(wheel)], cwd=tmp, env=env, timeout=180)
    return bindir, env | {"PATH": f"{bindir}{os.pathsep}{env.get('PATH', '')}"}


def test_wheel_ships_the_schemas(tmp_path_factory, installed):
    """Every JSON schema of the checkout is a file inside the installed package."""
    bindir, env = installed
    proc = _run([str(bindir / "python"), "-c",
                 "import importlib.resources as r; print(*sorted(p.name for p in "
                 "(r.files('contactart_data') / 'schemas').iterdir() if p.name.endswith('.json')))"],
                cwd=tmp_path_factory.mktemp("cwd"), env=env)
    expected = sorted(p.name for p in (REPO / "schemas").glob("*.json"))
    assert expected and proc.stdout.split() == expected


def test_installed_cli_runs_outside_the_checkout(tmp_path_factory, installed):
    """`contactart assets generate/list`, `init` and `validate` from the wheel, run away from the checkout."""
    bindir, env = installed
    cwd = tmp_path_factory.mktemp("cwd")
    where = _run([str(bindir / "python"), "-c", "import contactart_data; print(contactart_data.__file__)"],
                 cwd=cwd, env=env).stdout.strip()
    assert Path(where).is_relative_to(bindir.parent), f"contactart_data imported from {where}, not the venv"
    assert not Path(where).is_relative_to(REPO)

    exe = str(bindir / "contactart")
    out = _run([exe, "assets", "generate", "--category", "laptop", "--count", "1", "--seed", "3", "--out",
                "assets"], cwd=cwd, env=env)
    assert "wrote 1 laptop instances" in out.stdout
    (meta,) = (cwd / "assets").glob("laptop-*/meta.json")
    # `list` reads every meta.json back and checks it against the packaged asset schema.
    out = _run([exe, "assets", "list", "assets"], cwd=cwd, env=env)
    assert meta.parent.name in out.stdout

    out = _run([exe, "init", "ds", "--categories", "laptop"], cwd=cwd, env=env)
    assert out.stdout.startswith("created ")
    out = _run([exe, "validate", "ds"], cwd=cwd, env=env)
    assert out.stdout.startswith("ok: ds"), out.stdout

