"""A ManiSkill3 env holding one contactart episode's object and physical hand, so ManiSkill's own tools replay it.

    gym.make("contactart_data.interop.maniskill_env:ContactArt-Replay-v1", episode={...})

(the `module:id` form makes gymnasium import this module, which registers the env; `replay_trajectory` passes the
id it finds in the exported json, so nothing else needs importing). The episode spec (`episode=` at creation,
`options={"reconfigure": True, "episode": {...}}` at reset: the exporter writes both, docs/interop.md) names:

    asset_dir, urdf        the episode's asset, unpacked from the store by the exporter
    joint_names            the object's active joints in stored order (checked against what ManiSkill loads)
    rest_qpos              {joint: value}, as the record stage sets it
    target_joint, qlimits, min_opening
                           success = the target joint opened past min_opening of its range (record/qa.py's rule)
    hand_shape [10]        MANO shape of the episode's hand; hand_model the stored hand model's identity
    gains                  the hand's PD gains (record.scene.GRASP_GAINS by default)
    camera                 {intrinsics, extrinsics, width, height} of a stored view: the human render camera

The scene is the record stage's (record/scene.py): the object on a fixed base with the same passive joint friction
and damping and no gravity on its links; the hand is SimHand's articulation (hand/sim_hand.add_hand_links: the same
links, joints, colliders and masses), with visuals added on its colliders so renders show it. Its controller is
`pd_joint_pos` over the hand's 51 joints in SimHand's order, with SimHand's force-mode gains per joint group.

Articulation names, and so the keys of `env_states/articulations`: "object" and "hand".
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.base_agent import BaseAgent
from mani_skill.agents.controllers.pd_joint_pos import PDJointPosControllerConfig
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SimConfig

from contactart_data.conventions.camera import sapien_pose_from_extrinsics
from contactart_data.errors import InteropError
from contactart_data.hand.layer import HandLayer
from contactart_data.hand.limits import joint_limits
from contactart_data.hand.resolve import load_hand_model_for
from contactart_data.hand.sim_hand import DriveGains, add_hand_links, rest_geometry
from contactart_data.record.scene import GRASP_GAINS, JOINT_DAMPING, JOINT_FRICTION

ENV_ID = "ContactArt-Replay-v1"
ENTRY = f"contactart_data.interop.maniskill_env:{ENV_ID}"
OBJECT_NAME = "object"
HAND_NAME = "hand"
CONTROL_MODE = "pd_joint_pos"
# One episode can last long at a high fps; replay lengths come from the json's elapsed_steps anyway.
MAX_EPISODE_STEPS = 100_000
_SKIN = [0.85, 0.66, 0.55, 1.0]


def _render_backend() -> str:
    """ManiSkill's render device: CUDA where there is one, else its CPU device ("sapien_cpu"); but "none" (no
    ManiSkill rendering) in a process that already renders with our renderer (contactart_data/sim.py). SAPIEN
    refuses a second render device in a process ("only supports single-GPU rendering"), ours took the first
    Vulkan device ("pci:0000:00:00.0" on lavapipe) and ManiSkill 3.0.1 cannot name it: its backend parser splits
    "pci:..." at the colon. Render with ManiSkill in a process of its own (tools/maniskill_frame.py does)."""
    if torch.cuda.is_available():
        return "sapien_cuda"
    from contactart_data.sim import shared_renderer

    return "none" if shared_renderer.cache_info().currsize else "sapien_cpu"


class ContactArtHand(BaseAgent):
    """SimHand's articulation as a ManiSkill agent. The class attributes below are set per episode by the env
    (a subclass per episode: BaseEnv builds agents from a class)."""

    uid = "contactart_hand"
    fix_root_link = True
    hand_shape: tuple[float, ...] = (0.0,) * 10
    hand_model: dict | None = None  # {name, side, sha256} as stored
    gains: DriveGains = GRASP_GAINS

    def _load_articulation(self, initial_pose=None) -> None:
        # The episode's own hand model, or a one-line HandModelError naming it (hand/resolve.py).
        model = load_hand_model_for(self.hand_model, where="the exported episode")
        shape = np.asarray(self.hand_shape, dtype=np.float64).reshape(10)
        joints, keypoints, vertices = rest_geometry(HandLayer(model, dtype=torch.float64), shape)
        builder = self.scene.create_articulation_builder()
        builder.set_name(HAND_NAME)
        builder.initial_pose = sapien.Pose()
        with tempfile.TemporaryDirectory(prefix="contactart-palm-") as work:
            add_hand_links(
                builder, model, joints, keypoints, vertices, joint_limits(model.side), sapien.physx.PhysxMaterial(1.0, 1.0, 0.0), 1000.0, HAND_NAME, Path(work),
            )
            skin = sapien.render.RenderMaterial(base_color=_SKIN)
            for link in builder.link_builders:
                for rec in link.collision_records:
                    if rec.type == "capsule":
                        link.add_capsule_visual(rec.pose, rec.radius, rec.length, skin)
                    elif rec.type == "convex_mesh":
                        link.add_visual_from_file(rec.filename, rec.pose, rec.scale, skin)
            self.robot = builder.build(name=HAND_NAME, fix_root_link=True)
        for link in self.robot.links:
            # As SimHand: a teleoperated hand is held by its drives; gravity would only add sag.
            for obj in link._objs:
                obj.disable_gravity = True
        self.robot_link_names = [link.name for link in self.robot.get_links()]

    @property
    def _controller_configs(self) -> dict[str, Any]:
        names = [j.name for j in self.robot.active_joints]
        stiffness, damping, force = (list(x) for x in zip(*(self.gains.for_joint(n) for n in names), strict=True))
        return {
            CONTROL_MODE: PDJointPosControllerConfig(
                names, lower=None, upper=None, stiffness=stiffness, damping=damping, force_limit=force,
                normalize_action=False, drive_mode="force",
            )
        }


def _check_spec(spec: dict | None) -> dict:
    if not spec:
        raise InteropError(f"{ENV_ID} needs an episode spec (episode=... at creation or options['episode'])")
    missing = [k for k in ("asset_dir", "urdf", "joint_names", "hand_shape") if k not in spec]
    if missing:
        raise InteropError(f"{ENV_ID} episode spec lacks {', '.join(missing)}")
    if not (Path(spec["asset_dir"]) / spec["urdf"]).is_file():
        raise InteropError(f"{ENV_ID}: missing URDF {Path(spec['asset_dir']) / spec['urdf']}")
    return spec


@register_env(ENV_ID, max_episode_steps=MAX_EPISODE_STEPS)
class ContactArtReplayEnv(BaseEnv):
    """One contactart episode's scene in ManiSkill: the object ("object") and the physical hand ("hand")."""

    SUPPORTED_REWARD_MODES = ["none", "sparse"]
    SUPPORTED_OBS_MODES = ["none", "state", "state_dict", "sensor_data", "rgb", "depth", "rgbd"]

    def __init__(self, *args, episode: dict | None = None, sim_freq: int = 240, control_freq: int = 15,
                 robot_uids=ContactArtHand, **kwargs):
        self._spec = _check_spec(episode)
        kwargs.setdefault("render_backend", _render_backend())
        kwargs.setdefault("sim_config", {})
        if isinstance(kwargs["sim_config"], dict):
            kwargs["sim_config"] = {**kwargs["sim_config"], "sim_freq": sim_freq, "control_freq": control_freq}
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sim_config(self) -> SimConfig:
        return SimConfig()

    def _episode_spec(self, options: dict | None) -> dict:
        if options and options.get("episode"):
            self._spec = _check_spec(options["episode"])
        return self._spec

    def _load_agent(self, options: dict, initial_agent_poses=None, build_separate: bool = False) -> None:
        spec = self._episode_spec(options)
        gains = DriveGains(**spec["gains"]) if spec.get("gains") else GRASP_GAINS
        agent_cls = type(
            "ContactArtHand", (ContactArtHand,),
            {"hand_shape": tuple(float(x) for x in spec["hand_shape"]), "hand_model": spec.get("hand_model"),
             "gains": gains},
        )
        self.robot_uids = agent_cls
        super()._load_agent(options, sapien.Pose(), build_separate)

    def _load_scene(self, options: dict) -> None:
        spec = self._spec
        loader = self.scene.create_urdf_loader()
        loader.name = OBJECT_NAME
        loader.fix_root_link = True
        builder = loader.parse(str(Path(spec["asset_dir"]) / spec["urdf"]))["articulation_builders"][0]
        builder.initial_pose = sapien.Pose()
        self.object = builder.build(name=OBJECT_NAME)
        names = [j.name for j in self.object.active_joints]
        if names != list(spec["joint_names"]):
            raise InteropError(
                f"{ENV_ID}: ManiSkill loads joints {names} from {spec['urdf']}, the episode stores "
                f"{list(spec['joint_names'])}"
            )
        for link in self.object.links:
            for obj in link._objs:
                obj.disable_gravity = True
        for joint in self.object.active_joints:
            for obj in joint._objs:
                obj.set_friction(JOINT_FRICTION)
                obj.set_drive_properties(0.0, JOINT_DAMPING)
        rest = spec.get("rest_qpos") or {}
        self._rest_qpos = torch.tensor([[float(rest.get(n, 0.0)) for n in names]], dtype=torch.float32)
        self._target = names.index(spec["target_joint"]) if spec.get("target_joint") in names else None
        limits = np.asarray(spec.get("qlimits") or [[0.0, 1.0]] * len(names), dtype=np.float64).reshape(-1, 2)
        self._target_low = float(limits[self._target, 0]) if self._target is not None else 0.0
        self._target_span = max(float(np.ptp(limits[self._target])), 1e-6) if self._target is not None else 1.0
        self._min_opening = float(spec.get("min_opening", 0.2))

    @property
    def _default_human_render_camera_configs(self):
        cam = self._spec.get("camera")
        if cam:
            k = np.asarray(cam["intrinsics"], dtype=np.float64)
            pose = sapien.Pose(sapien_pose_from_extrinsics(np.asarray(cam["extrinsics"], dtype=np.float64)))
            return [CameraConfig("render_camera", pose, int(cam["width"]), int(cam["height"]), intrinsic=k,
                                 near=0.01, far=10.0)]
        from mani_skill.utils import sapien_utils

        return [CameraConfig("render_camera", sapien_utils.look_at([1.2, -0.9, 0.9], [0.0, 0.0, 0.3]),
                             512, 512, 1.0, 0.01, 10.0)]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        self.object.set_qpos(self._rest_qpos.repeat(len(env_idx), 1))
        self.object.set_qvel(torch.zeros_like(self._rest_qpos).repeat(len(env_idx), 1))

    def evaluate(self) -> dict:
        qpos = self.object.get_qpos()
        if self._target is None:
            opened = torch.zeros(self.num_envs, device=self.device)
        else:
            opened = (qpos[:, self._target] - self._target_low) / self._target_span
        return {"success": opened >= self._min_opening, "opening": opened}

    def _get_obs_extra(self, info: dict) -> dict:
        return {
            "object_root_pose": self.object.root_pose.raw_pose,
            "object_qpos": self.object.get_qpos(),
            "object_qvel": self.object.get_qvel(),
        }

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        return info["success"].to(torch.float32)
