"""Read an exported LeRobot dataset with lerobot's own reader (0.4.4), offline, and compare it with expected values.

    python tools/lerobot_check.py EXPORT_DIR --expect expected.npz [--frames]

expected.npz (tests/test_interop_lerobot.py writes it from the store): `state` [N, D], `action` [N, 51],
`lengths` [E], `fps`, `tasks` (per episode), and with --frames `rgb_<view>` [N, H, W, 3].

Checks, each an assertion: LeRobotDatasetMetadata's codebase version, episode count, frame count, fps, episode
lengths and tasks; LeRobotDataset's length and, for every frame, observation.state and action equal to the
expected ones bit for bit, index / episode_index / task as written; with --frames, every video frame decoded by
lerobot (torchcodec) close to the stored RGB (mean absolute error, AV1 at crf 30). Prints one line of figures.

Run it in a process of its own. lerobot 0.4.4 imports torchvision at module level, and every torchvision build
for this machine is a CUDA build that fails to import beside CPU torch 2.13. Its read path needs torchvision only
for `transforms.ToTensor` (image features, which the export does not write) and for the pyav/video_reader video
backends (the default, torchcodec, needs none). So, when torchvision does not import, a stand-in module with a
ToTensor and nothing else is installed before lerobot is imported (docs/interop.md, "LeRobot").
"""

from __future__ import annotations

import argparse
import os
import sys
import types
from pathlib import Path

# lerobot asks the Hub only when a local file is missing: make that fail at once instead of after a DNS timeout.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def _torchvision_stand_in() -> bool:
    """Install the stand-in (module docstring) when torchvision does not import; True when it did."""
    try:
        import torchvision  # noqa: F401

        return False
    except Exception:
        pass
    import datasets  # noqa: F401  (first: datasets.config probes torchvision's spec at import)
    import numpy as np
    import torch

    class ToTensor:
        """torchvision.transforms.ToTensor: HWC uint8 -> CHW float32 in [0, 1]."""

        def __call__(self, pic):
            a = np.asarray(pic)
            a = a[:, :, None] if a.ndim == 2 else a
            t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)
            return t.float().div(255) if t.dtype == torch.uint8 else t.float()

    def unavailable(*_args, **_kwargs):
        raise RuntimeError("torchvision stand-in: only video_backend='torchcodec' decodes video here")

    tv = types.ModuleType("torchvision")
    tv.__version__ = "0.0.0+contactart-stand-in"
    tv.transforms = types.ModuleType("torchvision.transforms")
    tv.transforms.ToTensor = ToTensor
    tv.io = types.ModuleType("torchvision.io")
    tv.io.VideoReader = unavailable
    tv.set_video_backend = unavailable
    sys.modules.update({"torchvision": tv, "torchvision.transforms": tv.transforms, "torchvision.io": tv.io})
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("export", type=Path)
    parser.add_argument("--expect", type=Path, required=True)
    parser.add_argument("--frames", action="store_true", help="also decode and compare every video frame")
    args = parser.parse_args()
    import numpy as np

    stand_in = _torchvision_stand_in()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    want = np.load(args.expect)
    repo_id = "contactart/export"
    meta = LeRobotDatasetMetadata(repo_id, root=args.export)
    lengths = want["lengths"]
    assert meta.info["codebase_version"] == "v3.0", meta.info["codebase_version"]
    assert meta.total_episodes == len(lengths), (meta.total_episodes, len(lengths))
    assert meta.total_frames == int(lengths.sum()), (meta.total_frames, int(lengths.sum()))
    assert meta.fps == int(want["fps"]), (meta.fps, int(want["fps"]))
    assert list(meta.episodes["length"]) == lengths.tolist()
    tasks = [str(t) for t in want["tasks"]]
    assert [meta.episodes[k]["tasks"][0] for k in range(len(lengths))] == tasks
    ds = LeRobotDataset(repo_id, root=args.export, video_backend="torchcodec")
    assert len(ds) == meta.total_frames and ds.num_episodes == len(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    worst_rgb = 0.0
    keys = sorted(k for k in want.files if k.startswith("rgb_")) if args.frames else []
    for i in range(len(ds)):
        if keys:
            item = ds[i]
        else:
            item = ds.hf_dataset[i]  # the parquet row through lerobot's own loader, no video decoding
        k = int(np.searchsorted(starts, i, side="right") - 1)
        assert int(item["index"]) == i and int(item["episode_index"]) == k
        np.testing.assert_array_equal(np.asarray(item["observation.state"], dtype=np.float32), want["state"][i])
        np.testing.assert_array_equal(np.asarray(item["action"], dtype=np.float32), want["action"][i])
        if keys:
            assert item["task"] == tasks[k], (item["task"], tasks[k])
            for key in keys:
                got = item[f"observation.images.view_{key[4:]}"].numpy()  # [3, H, W] in [0, 1]
                ref = want[key][i].transpose(2, 0, 1) / 255.0
                worst_rgb = max(worst_rgb, float(np.abs(got - ref).mean()))
    if keys:
        assert worst_rgb < 0.05, worst_rgb
    print(f"lerobot ok: episodes {meta.total_episodes}, frames {meta.total_frames}, fps {meta.fps}, "
          f"state {tuple(want['state'].shape)}, videos {len(meta.video_keys)}, worst frame mean abs error "
          f"{worst_rgb:.4f}, torchvision stand-in {stand_in}")


if __name__ == "__main__":
    main()
