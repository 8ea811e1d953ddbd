"""Episodes out as a LeRobot v3.0 dataset, written with pyarrow and PyAV (lerobot itself is not needed to write).

Layout (as lerobot 0.4.4 reads it: lerobot/datasets/utils.py, lerobot_dataset.py; docs/interop.md):

    meta/info.json                                   codebase_version "v3.0", fps, totals, features, path templates
    meta/stats.json                                  min, max, mean, std, count, q01 ... q99 of every feature
    meta/tasks.parquet                               task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, tasks, data and video locations,
                                                     dataset_from_index / dataset_to_index, per-episode stats
    data/chunk-CCC/file-FFF.parquet                  one file per episode (CCC = k // 1000, FFF = k % 1000)
    videos/observation.images.view_V/chunk-CCC/file-FFF.mp4
                                                     one file per episode and view: AV1 (libsvtav1, yuv420p, g=2,
                                                     crf=30, preset=12, lerobot's own encoder settings)
    meta/contactart.json                             which store episode each episode is, its category, joint names

Per frame t of an episode with T frames:
    observation.state   float32 [61 + J]  MANO pose (48, axis-angle, global first), shape (10), trans (3), then the
                                          object's qpos, zero-padded to J = the most joints of any exported episode
    action              float32 [51]      the next frame's MANO pose and trans (the last frame repeats its own)
    observation.images.view_V             the stored RGB of view V, for every view all episodes have

One task per category ("open the laptop"). Per-episode files make the export resumable: an episode whose files
exist (each written to a temporary name and renamed) is not written again; the meta files are written last.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data.errors import InteropError
from contactart_data.store import Dataset, EpisodeReader

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
HAND_STATE = 48 + 10 + 3  # MANO pose, shape, trans
ACTION_DIM = 48 + 3
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
# lerobot's encoder (video_utils.encode_video_frames, _get_codec_options): AV1 that its torchcodec decoder reads.
VIDEO_CODEC = "libsvtav1"
VIDEO_OPTIONS = {"g": "2", "crf": "30", "preset": "12"}


def task_of(category: str) -> str:
    """The LeRobot task string of a category's episodes."""
    return f"open the {category}"


def _imports():
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise InteropError(f"LeRobot export needs pyarrow and av ({exc.name} is missing): "
                           "pip install 'contactart-data[lerobot]'") from None
    return av, pa, pq


def _location(k: int) -> tuple[int, int]:
    return k // CHUNKS_SIZE, k % CHUNKS_SIZE


def episode_frames(ep: EpisodeReader, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(observation.state [T, 61 + n_joints], action [T, 51]) of a stored episode (module docstring)."""
    arr = ep.read_arrays(["sim/hand_pose", "sim/hand_shape", "sim/hand_trans", "sim/qpos"])
    t = int(ep.attrs["n_frames"])
    qpos = np.zeros((t, n_joints), dtype=np.float32)
    qpos[:, : arr["sim/qpos"].shape[1]] = arr["sim/qpos"]
    state = np.concatenate(
        [arr["sim/hand_pose"], np.tile(arr["sim/hand_shape"], (t, 1)), arr["sim/hand_trans"], qpos], axis=1
    ).astype(np.float32)
    hand = np.concatenate([arr["sim/hand_pose"], arr["sim/hand_trans"]], axis=1).astype(np.float32)
    action = np.concatenate([hand[1:], hand[-1:]], axis=0)
    return state, action


def _feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's per-episode stats (compute_stats.get_feature_stats) over axis 0; quantiles exact (np.quantile)
    where lerobot interpolates a histogram."""
    x64 = x.astype(np.float64)
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x64.mean(axis=0), "std": x64.std(axis=0)}
    out.update({k: np.quantile(x64, q, axis=0) for k, q in QUANTILES.items()})
    out = {k: np.atleast_1d(v) for k, v in out.items()}
    out["count"] = np.array([len(x)], dtype=np.int64)
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 [T, H, W, 3] frames scaled to [0, 1], shaped [3, 1, 1] as lerobot stores them."""
    x = frames.astype(np.float64) / 255.0
    axes = (0, 1, 2)
    out = {"min": x.min(axis=axes), "max": x.max(axis=axes), "mean": x.mean(axis=axes), "std": x.std(axis=axes)}
    out.update({k: np.quantile(x, q, axis=axes) for k, q in QUANTILES.items()})
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(frames)], dtype=np.int64)
    return out


def _aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """lerobot's compute_stats.aggregate_feature_stats: count-weighted means, pooled variance, min of mins."""
    counts = np.array([float(s["count"][0]) for s in stats])
    total = counts.sum()
    shape = (-1,) + (1,) * (np.asarray(stats[0]["mean"]).ndim)
    w = counts.reshape(shape)
    means = np.stack([s["mean"] for s in stats])
    mean = (means * w).sum(0) / total
    var = ((np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2) * w).sum(0) / total
    out = {"min": np.min(np.stack([s["min"] for s in stats]), 0), "max": np.max(np.stack([s["max"] for s in stats]), 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)], dtype=np.int64)}
    out.update({k: (np.stack([s[k] for s in stats]) * w).sum(0) / total for k in QUANTILES})
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def _write_video(av, path: Path, frames: np.ndarray, fps: int) -> dict[str, Any]:
    """Encode uint8 [T, H, W, 3] to path (via a temporary name); returns the feature's `info` as lerobot writes it."""
    tmp = path.with_name(path.name + ".partial.mp4")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(tmp), "w") as out:
        stream = out.add_stream(VIDEO_CODEC, fps, options=VIDEO_OPTIONS)
        stream.pix_fmt = "yuv420p"
        stream.height, stream.width = frames.shape[1:3]
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    os.replace(tmp, path)
    return {"video.height": int(frames.shape[1]), "video.width": int(frames.shape[2]), "video.codec": "av1",
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": int(fps), "video.channels": 3,
            "has_audio": False}


def _write_parquet(pq, table, path: Path) -> None:
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, tmp, compression="snappy")
    os.replace(tmp, path)


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet: lerobot reads it with pandas and takes the task string from the index, so the pandas
    index metadata must be there (without it the task names silently become 0, 1, ...)."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    meta = {"index_columns": ["__index_level_0__"], "column_indexes": [],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def export_lerobot(ds: Dataset, episode_ids: list[str], out: Path, *, progress: Any = None) -> dict[str, Any]:
    """Write the LeRobot v3.0 dataset of `episode_ids` into `out` (module docstring); resumes. Returns info.json."""
    av, pa, pq = _imports()
    out = Path(out)
    readers = [ds.episode(e) for e in episode_ids]
    rates = sorted({float(r.attrs["fps"]) for r in readers})
    if len(rates) > 1 or rates[0] != int(rates[0]):
        raise InteropError(f"LeRobot needs one integer fps per dataset; the episodes record at {rates}: export "
                           "them separately (--episodes)")
    fps = int(rates[0])
    views = sorted(set.intersection(*(set(r.view_ids()) for r in readers)), key=int)
    n_joints = max(len(r.attrs["joint_names"]) for r in readers)
    tasks = sorted({task_of(r.attrs["category"]) for r in readers})
    state_names = ([f"hand_pose_{i}" for i in range(48)] + [f"hand_shape_{i}" for i in range(10)]
                   + [f"hand_trans_{a}" for a in "xyz"] + [f"object_qpos_{j}" for j in range(n_joints)])
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": [HAND_STATE + n_joints], "names": state_names},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": state_names[:48] + state_names[58:61]},
    }
    progress_dir = out / ".contactart-episodes"
    progress_dir.mkdir(parents=True, exist_ok=True)
    rows, all_stats, start = [], [], 0
    for k, ep in enumerate(readers):
        chunk, file = _location(k)
        t = int(ep.attrs["n_frames"])
        done = progress_dir / f"{k:06d}.json"
        record = json.loads(done.read_text()) if done.is_file() else None
        if record is None or record["episode"] != ep.episode_id:
            state, action = episode_frames(ep, n_joints)
            frame_index = np.arange(t, dtype=np.int64)
            columns = {
                "observation.state": state, "action": action,
                "timestamp": (frame_index / fps).astype(np.float32), "frame_index": frame_index,
                "episode_index": np.full(t, k, np.int64), "index": np.arange(start, start + t, dtype=np.int64),
                "task_index": np.full(t, tasks.index(task_of(ep.attrs["category"])), np.int64),
            }
            table = pa.table({
                name: (pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1]) if v.ndim == 2
                       else pa.array(v)) for name, v in columns.items()})
            _write_parquet(pq, table, out / f"data/chunk-{chunk:03d}/file-{file:03d}.parquet")
            stats = {name: _feature_stats(v) for name, v in columns.items()}
            video_info = {}
            for view in views:
                key = f"observation.images.view_{view}"
                frames = np.asarray(ep[f"views/{view}/rgb"])
                video_info[key] = _write_video(av, out / f"videos/{key}/chunk-{chunk:03d}/file-{file:03d}.mp4",
                                               frames, fps)
                stats[key] = _image_stats(frames)
            record = {"episode": ep.episode_id, "length": t, "stats": _jsonable(stats), "video_info": video_info}
            done.write_text(json.dumps(record))
        stats = {f: {s: np.asarray(v) for s, v in st.items()} for f, st in record["stats"].items()}
        all_stats.append(stats)
        row: dict[str, Any] = {
            "episode_index": k, "tasks": [task_of(ep.attrs["category"])], "length": t,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": start, "dataset_to_index": start + t,
        }
        for view in views:
            key = f"observation.images.view_{view}"
            row.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                        f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": t / fps})
            features.setdefault(key, {"dtype": "video", "shape": [record["video_info"][key]["video.height"],
                                                                   record["video_info"][key]["video.width"], 3],
                                      "names": ["height", "width", "channels"],
                                      "info": record["video_info"][key]})
        for name, st in record["stats"].items():
            for s, v in st.items():
                row[f"stats/{name}/{s}"] = v  # images: nested [3][1][1], as lerobot writes them
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        rows.append(row)
        start += t
        if progress:
            progress(ep.episode_id)
    features.update(DEFAULT_FEATURES)
    _write_parquet(pq, pa.Table.from_pylist(rows), out / "meta/episodes/chunk-000/file-000.parquet")
    _write_parquet(pq, _tasks_table(pa, tasks), out / "meta/tasks.parquet")
    (out / "meta/stats.json").write_text(json.dumps(
        _jsonable({f: _aggregate([s[f] for s in all_stats]) for f in all_stats[0]}), indent=1))
    (out / "meta/contactart.json").write_text(json.dumps({
        "source": {"dataset": str(ds.path), "snapshot": ds.snapshot_id},
        "episodes": [{"episode_index": k, "episode_id": r.episode_id, "category": r.attrs["category"],
                      "asset_id": r.attrs["asset_id"], "joint_names": list(r.attrs["joint_names"])}
                     for k, r in enumerate(readers)],
        "views": views,
    }, indent=1))
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": "mano_hand", "total_episodes": len(readers),
        "total_frames": start, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(readers)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if views else None,
        "features": features,
    }
    tmp = out / "meta/info.json.partial"
    tmp.write_text(json.dumps(info, indent=1))
    os.replace(tmp, out / "meta/info.json")
    shutil.rmtree(progress_dir)  # resume state; the export is whole now
    return info
