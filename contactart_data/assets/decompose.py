"""Approximate convex decomposition of a link's collision mesh with CoACD, once per asset, cached.

SAPIEN collides a mesh file as its convex hull. An imported link whose collision mesh is not convex (an open
box, a bowed handle) then collides a hull that closes over its cavities: on a PartNet-Mobility safe the hulls
of its body's pieces held 10x the volume of the body, and the hand touched air centimetres from any labelled
surface (physics agreement 0.00-0.01). CoACD splits the mesh into convex pieces that follow it.

    pieces = decompose(vertices, faces, COACD_PARAMS)   # [(vertices [V,3], faces [F,3]), ...]

CoACD runs in a subprocess (a crash in its C++ code costs the link, not the import), seeded, so the
pieces are the same on every run on one machine; `cache_key` names them by a hash of the mesh, the
parameters and the CoACD version, and the importer keeps them in the asset folder (`collision/<key>/`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from contactart_data.errors import AssetError

# CoACD's defaults, seed fixed, but preprocess_resolution 100 (default 50): its manifold preprocessing remeshes
# on a voxel grid of that many cells along the mesh's size, which offsets the pieces by up to half a cell. At
# 50 the shell of microwave 7310's body came out 8.9 mm (p95) off its visual surface and one recorded episode
# read physics agreement 0.919; at 100, 4.6 mm and 0.980-1.000 over four episodes, for ~3x CoACD's time
# (docs/assets.md, "Collision geometry"). The concavity threshold is not what limits it: 0.03 instead of 0.05
# left that shell at 16.8 vs 17.3 mm (p95, whole-link runs at resolution 100).
COACD_PARAMS = {"threshold": 0.05, "max_convex_hull": -1, "preprocess_mode": "auto", "preprocess_resolution": 100,
                "resolution": 2000, "mcts_nodes": 20, "mcts_iterations": 150, "mcts_max_depth": 3, "pca": False,
                "merge": True, "seed": 0}
CACHE_DIR = "collision"
TIMEOUT_S = 1800.0


def coacd_version() -> str:
    """The installed CoACD version (part of the cache key)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("coacd")
    except PackageNotFoundError:
        raise AssetError("--collision coacd needs CoACD: pip install coacd (bash .ci/setup.sh installs it)") from None


def cache_key(vertices: np.ndarray, faces: np.ndarray, params: dict) -> str:
    """A hash of the mesh (float64 vertices, int64 faces), the parameters and the CoACD version: 16 hex digits."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    h.update(coacd_version().encode())
    return h.hexdigest()[:16]


def _run(src: str, out: str, params: dict) -> None:
    """The subprocess: CoACD on the mesh in `src` (npz: vertices, faces), pieces saved to `out` (npz)."""
    import coacd

    coacd.set_log_level("error")
    with np.load(src) as data:
        mesh = coacd.Mesh(data["vertices"], data["faces"])
    parts = coacd.run_coacd(mesh, **params)
    np.savez(out, **{f"v{i}": np.asarray(v, np.float64) for i, (v, _) in enumerate(parts)},
             **{f"f{i}": np.asarray(f, np.int64) for i, (_, f) in enumerate(parts)})


def decompose(vertices: np.ndarray, faces: np.ndarray, params: dict | None = None,
              workdir: str | Path | None = None, what: str = "mesh") -> list[tuple[np.ndarray, np.ndarray]]:
    """Convex pieces [(vertices, faces)] of a mesh, by CoACD in a subprocess (a plain one: scripts need no
    `if __name__ == "__main__"` guard); if CoACD fails with its automatic manifold preprocessing, once more
    with preprocessing on; then an AssetError naming `what`."""
    import subprocess
    import sys
    import tempfile

    params = dict(COACD_PARAMS if params is None else params)
    coacd_version()
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        src, out = str(Path(tmp) / "mesh.npz"), str(Path(tmp) / "pieces.npz")
        np.savez(src, vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces, np.int64))
        err = ""
        for mode in dict.fromkeys([params["preprocess_mode"], "on"]):
            run = subprocess.run([sys.executable, "-m", "contactart_data.assets.decompose", src, out,
                                  json.dumps({**params, "preprocess_mode": mode})],
                                 capture_output=True, text=True, timeout=TIMEOUT_S)
            if run.returncode == 0 and Path(out).is_file():
                with np.load(out) as data:
                    n = len(data.files) // 2
                    return [(data[f"v{i}"], data[f"f{i}"]) for i in range(n)]
            err = (run.stderr.strip().splitlines() or [f"exit code {run.returncode}"])[-1]
    raise AssetError(f"CoACD failed on {what}: {err}")


if __name__ == "__main__":
    import sys

    _run(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))
