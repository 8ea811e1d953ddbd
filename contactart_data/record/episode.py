"""One recorded episode: build the scene, run an operator, record the simulator's ground truth at `fps`."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from contactart_data.contact import episode_agreement
from contactart_data.conventions.seeds import stable_seed
from contactart_data.hand.model import HandModel, hand_model_identity
from contactart_data.record import qa
from contactart_data.record.scene import GRASP_GAINS, PRESS_GAINS, FrameState, RecordScene
from contactart_data.record.scripted import ScriptedOperator, ScriptedParams, sample_params
from contactart_data.record.trajectory import Trajectory


@dataclass
class RecordedEpisode:
    """Arrays and attributes of one episode, ready for `WriteBatch.add_episode`."""

    attrs: dict
    arrays: dict[str, np.ndarray]
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    reasons: list[str] = field(default_factory=list)


def _stack(frames: list[FrameState], shape: np.ndarray, keypoints: np.ndarray) -> dict[str, np.ndarray]:
    counts = [len(f.contacts) for f in frames]
    contacts = np.concatenate([f.contacts for f in frames]) if sum(counts) else np.zeros((0, 13))
    return {
        "sim/link_pose": np.stack([f.link_pose for f in frames]),
        "sim/qpos": np.stack([f.qpos for f in frames]),
        "sim/qvel": np.stack([f.qvel for f in frames]),
        "sim/hand_pose": np.stack([f.hand_pose for f in frames]).astype(np.float32),
        "sim/hand_shape": np.asarray(shape, dtype=np.float32),
        "sim/hand_trans": np.stack([f.hand_trans for f in frames]).astype(np.float32),
        "sim/hand_keypoints": np.asarray(keypoints).astype(np.float32),
        "sim/hand_qpos": np.stack([f.hand_qpos for f in frames]).astype(np.float32),
        "sim/contact_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "sim/contact_position": contacts[:, 0:3].astype(np.float32),
        "sim/contact_normal": contacts[:, 3:6].astype(np.float32),
        "sim/contact_impulse": contacts[:, 6:9].astype(np.float32),
        "sim/contact_separation": contacts[:, 9].astype(np.float32),
        "sim/contact_links": contacts[:, 10:12].astype(np.int16),
    }


def record_episode(
    asset_dir: Path,
    meta: dict,
    hand_model: HandModel,
    seed: int,
    *,
    operator: str = "scripted",
    trajectory: Trajectory | None = None,
    fps: float = 15.0,
    sim_hz: float = 240.0,
    qa_config: qa.QAConfig | None = None,
    scripted_params: ScriptedParams | None = None,
    operator_attrs: dict | None = None,
    sample_seed: int | None = None,
    variety: str = "narrow",
) -> RecordedEpisode:
    """Simulate one episode and return what was recorded, with its QA verdict; `sample_seed`: the seed of the
    instance's surface samples in the store the episode goes to (contact.surface_sample_seed; default: a
    store of the current schema), which the physics/label agreement gate uses; `variety`: the scripted
    operator's (record.scripted.sample_params), unused with `scripted_params`."""
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    shape = np.zeros(10)
    if trajectory is not None and trajectory.hand_shape is not None:
        shape = np.asarray(trajectory.hand_shape, dtype=np.float64)
    params = None
    if operator == "scripted":
        params = scripted_params if scripted_params is not None else sample_params(meta, rng, asset_dir, variety)
    gains = PRESS_GAINS if params is not None and params.grasp == "press" else GRASP_GAINS
    scene = RecordScene(asset_dir, meta, hand_model, shape, sim_hz, gains=gains)
    qa_config = qa_config or qa.QAConfig()
    if operator == "scripted":
        program = ScriptedOperator(meta, params, scene.hand.keypoints, scene.hand.rest_joints[0])
        duration = program.t_end
        target_link = params.target_link
        op_attrs = {"type": "scripted", **params.as_dict()}
    elif operator == "trajectory":
        if trajectory is None or trajectory.kind != "mano":
            raise ValueError("the trajectory operator needs a MANO trajectory (fit keypoints first)")
        program = None
        duration = float(trajectory.timestamps[-1] - trajectory.timestamps[0])
        target_link = _default_target(meta)
        op_attrs = {"type": "trajectory", "frames": len(trajectory), **(operator_attrs or {})}
    else:
        raise ValueError(f"unknown operator {operator!r}")

    def command(t: float) -> tuple[np.ndarray, np.ndarray]:
        if program is not None:
            return program.command(t)
        sample = trajectory.sample([trajectory.timestamps[0] + t])
        return sample.hand_pose[0].astype(np.float64), sample.hand_trans[0].astype(np.float64)

    pose0, trans0 = command(0.0)
    scene.hand.set_state(pose0, trans0)
    target_index = scene.link_names.index(target_link)
    target_links = {target_index} | {
        i for i, name in enumerate(scene.link_names) if _parent_chain(meta, name, target_link)
    }
    joint_index = scene.joint_names.index(
        next(p["joint"]["name"] for p in meta["parts"] if p["link"] == target_link)
    )
    n_frames = int(np.floor(duration * fps + 1e-6)) + 1  # + 1e-6: 123.99999 frames of float time are 124
    frames: list[FrameState] = []
    dt = 1.0 / sim_hz
    step = 0
    for frame in range(n_frames):
        t_frame = frame / fps
        while step * dt < t_frame - 1e-9:
            t = step * dt
            if program is not None and program.phase(t) == "close":
                # Proximity within PhysX's contact offset (its speculative points) tells the fingers to stop.
                near = scene.contacts(max_separation=np.inf)
                touching = {int(c[10]) for c in near if int(c[11]) in target_links}
                if len(touching - {0}) < 2 or program.closure < program.min_closure:
                    program.closure = min(1.0, program.closure + dt / program.params.close_time)
            if program is not None:
                # The operator sees the part: a friction grip is carried along with it, not ahead of it.
                program.q_seen = float(scene.object.get_qpos()[joint_index])
            pose, trans = command(t)
            scene.hand.set_target(pose, trans)
            scene.step(1)
            step += 1
        frames.append(scene.state())
    # The recorded frames' keypoints in one batched MANO call: bit for bit the per-frame ones, ~2 ms a frame less.
    keypoints = scene.hand.keypoints_batch(np.stack([f.hand_pose for f in frames]),
                                           np.stack([f.hand_trans for f in frames]))
    arrays = _stack(frames, shape, keypoints)
    arrays["sim/time"] = np.arange(n_frames, dtype=np.float64) / fps
    lo, hi = np.asarray(meta["bbox"]["min"]), np.asarray(meta["bbox"]["max"])
    reasons = qa.check_episode(
        arrays["sim/qpos"], scene.qlimits, joint_index, arrays["sim/hand_keypoints"], (lo, hi),
        arrays["sim/contact_offsets"], arrays["sim/contact_separation"], arrays["sim/contact_links"],
        target_links, qa_config,
        part_boxes=[(p["box"]["center"], p["box"]["extents"]) for p in meta["parts"]],
    )
    agreement = None
    if qa_config.physics_agreement > 0 and len(arrays["sim/contact_position"]):
        # The label stage's own definition (contact.episode_agreement): PhysX contacts with a labelled contact
        # sample within qa_config.agreement_radius, labels at qa_config.label_threshold from the hand mesh.
        agreement = episode_agreement(
            asset_dir, meta, scene.link_names, arrays["sim/link_pose"], arrays["sim/contact_position"],
            arrays["sim/contact_offsets"], hand_model, arrays["sim/hand_pose"], arrays["sim/hand_shape"],
            arrays["sim/hand_trans"], qa_config.label_threshold, radius=qa_config.agreement_radius,
            seed=stable_seed("surface_samples", meta["id"]) if sample_seed is None else sample_seed)
        if agreement < qa_config.physics_agreement:
            reasons.append(qa.PHYSICS_LABEL_MISMATCH)
    import sapien

    attrs = {
        "category": meta["category"],
        "asset_id": meta["id"],
        "seed": int(seed),
        "n_frames": n_frames,
        "fps": float(fps),
        "sim_hz": float(sim_hz),
        "operator": op_attrs,
        "target_part": target_link,
        "target_joint": scene.joint_names[joint_index],
        "qa": {"passed": not reasons, "reasons": reasons, "config": qa_config.as_dict(),
               "physics_agreement": None if agreement is None else round(float(agreement), 4)},
        "link_names": scene.link_names,
        "joint_names": scene.joint_names,
        "qlimits": scene.qlimits.tolist(),
        "hand_model": hand_model_identity(hand_model),
        "hand_links": ["wrist", *[f"joint_{j}" for j in range(1, 16)]],
        "software": {"sapien": sapien.__version__},
    }
    return RecordedEpisode(attrs, arrays, sim_seconds=step * dt, wall_seconds=time.perf_counter() - start,
                           reasons=reasons)


def _default_target(meta: dict) -> str:
    from contactart_data.record.scripted import movable_parts

    return movable_parts(meta)[0]["link"]


def _parent_chain(meta: dict, link: str, ancestor: str) -> bool:
    """Whether `link` hangs below `ancestor` through fixed joints (a handle on a door)."""
    parts = {p["link"]: p for p in meta["parts"]}
    while link in parts and parts[link]["joint"] is not None:
        joint = parts[link]["joint"]
        if joint["parent"] == ancestor:
            return joint["type"] == "fixed"
        if joint["type"] != "fixed":
            return False
        link = joint["parent"]
    return False
