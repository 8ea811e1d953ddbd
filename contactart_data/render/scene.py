"""A render-only SAPIEN scene of one episode: kinematic link bodies, per-frame hand meshes, a table, lights, cameras.

Nothing is simulated: every link is a kinematic body placed at its recorded world pose, and the hand of frame
t is a precomputed mesh made visible only in frame t (cheaper than rebuilding a mesh per frame and view,
see docs/render.md). Randomised appearance (lights, part materials, table, background) is set per view from
that view's own seed and returned so it can be stored in the view attributes.
"""

from __future__ import annotations

import colorsys
import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from contactart_data.conventions.slots import SEG_BACKGROUND, SEG_FIRST_PART, SEG_HAND
from contactart_data.errors import ContactArtError
from contactart_data.render.cameras import Camera
from contactart_data.render.stereo import ActiveStereoSensor, StereoConfig
from contactart_data.sim import physics_scene

SHADERS = ("minimal", "default", "rt")
_HIDDEN = (0.0, 0.0, -1000.0)
RENDER_SLEEP_SHARE = 0.7  # of the expected render time, slept while a writer thread has work


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], fn)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def linear_depth(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z-depth from SAPIEN's [0, 1] depth buffer (1 = far plane = nothing hit -> 0)."""
    zbuf = np.asarray(zbuf, dtype=np.float32)
    z = np.empty(zbuf.shape, np.float32)
    linear_depth_into(zbuf, near, far, z)
    return z


def linear_depth_into(zbuf: np.ndarray, near: float, far: float, out: np.ndarray) -> np.ndarray:
    """`linear_depth` written into float32 `out`; returns the mask of pixels that hit nothing (set to 0)."""
    # float32 is enough: at 2 m with near 0.05, far 20 the rounding error is about 1e-5 m.
    np.multiply(zbuf, np.float32(far - near), out=out)
    np.subtract(np.float32(far), out, out=out)
    np.divide(np.float32(near * far), out, out=out)
    miss = zbuf >= 1.0
    np.copyto(out, 0.0, where=miss)
    return miss


def _to_uint8(color: np.ndarray) -> np.ndarray:
    """8-bit colour from a SAPIEN picture (uint8 already when the picture format is r8g8b8a8unorm)."""
    if color.dtype == np.uint8:
        return np.ascontiguousarray(color)
    return np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)


def label_map(link_names: list[str], meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Segmentation label -> what it is: 0 background (incl. table), 1 hand, 2+i link i of link_names."""
    roles = {p["link"]: p for p in meta.get("parts", [])}
    out: dict[str, dict[str, Any]] = {
        str(SEG_BACKGROUND): {"kind": "background"},
        str(SEG_HAND): {"kind": "hand"},
    }
    for i, name in enumerate(link_names):
        part = roles.get(name, {})
        out[str(SEG_FIRST_PART + i)] = {
            "kind": "part",
            "link": name,
            "link_index": i,
            "role": part.get("role", "other"),
            "semantic": part.get("semantic"),
        }
    return out


@dataclass
class Frame:
    """The pictures of one camera at one frame."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 m, 0 = no hit
    segmentation: np.ndarray  # [H, W] int16 labels
    stereo: dict[str, np.ndarray] | None = None


def set_shader(shader: str) -> None:
    """Select the camera shader for cameras created from now on (minimal, default or rt)."""
    import sapien

    if shader not in SHADERS:
        raise ContactArtError(f"unknown shader {shader!r}; known: {', '.join(SHADERS)}")
    sapien.render.set_camera_shader_dir(shader)


@contextlib.contextmanager
def uint8_color() -> Iterator[None]:
    """Cameras created (and added to a scene) inside get 8-bit Color pictures; SAPIEN's float default is restored.

    8-bit colour straight from the renderer is a quarter of the readback and needs no float conversion. The
    format is bound when a camera is created, and SAPIEN's setting is process-wide, hence the scope."""
    import sapien

    sapien.render.set_picture_format("Color", "r8g8b8a8unorm")
    try:
        yield
    finally:
        sapien.render.set_picture_format("Color", "r32g32b32a32sfloat")


class EpisodeScene:
    """The scene of one episode; `render_frames` renders all its frames for the current camera."""

    def __init__(
        self,
        asset_dir: str | Path,
        meta: dict[str, Any],
        link_names: list[str],
        link_pose: np.ndarray,
        hand_vertices: np.ndarray | None = None,
        hand_faces: np.ndarray | None = None,
        stereo: StereoConfig | None = None,
        shader: str = "minimal",
    ):
        import sapien

        from contactart_data.assets import read_urdf
        from contactart_data.sim import shared_renderer

        shared_renderer()  # one renderer per process: keeps the BRDF lookup table alive between scenes
        set_shader(shader)
        self.shader = shader
        self.meta = meta
        self.link_names = list(link_names)
        self.link_pose = np.asarray(link_pose, dtype=np.float64)
        self.n_frames = int(self.link_pose.shape[0])
        if self.link_pose.shape[1:] != (len(self.link_names), 7):
            raise ContactArtError(
                f"link_pose has shape {self.link_pose.shape}, expected [T, {len(self.link_names)}, 7] for link_names"
            )
        self.scene = scene = physics_scene()
        asset_dir = Path(asset_dir)
        robot = read_urdf(asset_dir / meta.get("urdf", "object.urdf"))
        visuals = {link.name: link.visuals for link in robot.links}
        missing = [n for n in self.link_names if n not in visuals]
        if missing:
            raise ContactArtError(f"episode link {missing[0]!r} is not a link of asset {meta.get('id')}")

        # Object links: one kinematic render body each, with the URDF's visual meshes and their materials.
        self.links = []
        self.materials: list[list[Any]] = []  # per link, the render materials whose colour we randomise
        self.base_colors: list[list[np.ndarray]] = []
        for name in self.link_names:
            entity = sapien.Entity()
            entity.name = f"link:{name}"
            body = sapien.render.RenderBodyComponent()
            mats, bases = [], []
            for geom in visuals[name]:
                if geom.kind != "mesh":
                    continue
                shape = sapien.render.RenderShapeTriangleMesh(
                    str(asset_dir / geom.filename), np.asarray(geom.size, dtype=np.float32)
                )
                shape.local_pose = sapien.Pose(np.asarray(geom.origin, dtype=np.float64))
                for part in shape.parts:
                    mats.append(part.material)
                    bases.append(np.asarray(part.material.base_color, dtype=np.float64))
                body.attach(shape)
            entity.add_component(body)
            scene.add_entity(entity)
            self.links.append(entity)
            self.materials.append(mats)
            self.base_colors.append(bases)

        # The hand: one mesh entity per frame, hidden far below the table except in its own frame.
        self.hands = []
        self.hand_material = None
        if hand_vertices is not None:
            if hand_faces is None:
                raise ContactArtError("hand vertices given without faces")
            hand_vertices = np.asarray(hand_vertices, dtype=np.float32)
            faces = np.asarray(hand_faces, dtype=np.uint32)
            if hand_vertices.shape[0] != self.n_frames:
                raise ContactArtError(
                    f"hand vertices for {hand_vertices.shape[0]} frames, episode has {self.n_frames}"
                )
            self.hand_material = sapien.render.RenderMaterial(base_color=[0.8, 0.6, 0.5, 1.0], roughness=0.7)
            uvs = np.zeros((hand_vertices.shape[1], 2), dtype=np.float32)
            for t in range(self.n_frames):
                verts = hand_vertices[t]
                normals = vertex_normals(verts.astype(np.float64), faces.astype(np.int64)).astype(np.float32)
                shape = sapien.render.RenderShapeTriangleMesh(verts, faces, normals, uvs, self.hand_material)
                body = sapien.render.RenderBodyComponent()
                body.attach(shape)
                entity = sapien.Entity()
                entity.name = f"hand:{t}"
                entity.add_component(body)
                entity.set_pose(sapien.Pose(_HIDDEN))
                scene.add_entity(entity)
                self.hands.append(entity)
        self._shown_hand: int | None = None

        # Table top (labelled background) under the object's bottom face at z = 0.
        table = scene.create_actor_builder()
        self.table_material = sapien.render.RenderMaterial(base_color=[0.5, 0.45, 0.4, 1.0], roughness=0.8)
        table.add_box_visual(half_size=[2.0, 2.0, 0.01], material=self.table_material)
        self.table = table.build_static(name="table")
        self.table.set_pose(sapien.Pose([0.0, 0.0, -0.0105]))  # 0.5 mm under z = 0, so no z-fighting

        self.key_light = scene.add_directional_light([0.0, 0.0, -1.0], [1.0, 1.0, 1.0], shadow=False)
        self.fill_light = scene.add_point_light([1.0, 1.0, 2.0], [1.0, 1.0, 1.0], shadow=False)
        scene.ambient_light = [0.3, 0.3, 0.3]

        # Segmentation: SAPIEN's per-entity id (channel 1) -> our label.
        ids = {e.per_scene_id: SEG_FIRST_PART + i for i, e in enumerate(self.links)}
        ids.update({e.per_scene_id: SEG_HAND for e in self.hands})
        self._lut = np.zeros(max(ids) + 2 if ids else 2, dtype=np.int16)
        for sid, label in ids.items():
            self._lut[sid] = label

        self.mount = sapien.Entity()
        self.mount.name = "camera_mount"
        scene.add_entity(self.mount)
        self.camera = None
        self._camera_size: tuple[int, int] | None = None
        with uint8_color():
            self.sensor = ActiveStereoSensor(scene, self.mount, stereo) if stereo is not None else None
        self._background: np.ndarray | None = None  # uint8 colour of pixels where nothing was hit
        self._background_cache: tuple[Any, np.ndarray] | None = None
        self._submitted_at = 0.0
        self._render_times: list[float] = []  # seconds from take_picture to the colour picture, recent frames

    # -- per frame ---------------------------------------------------------------------------------------
    def set_frame(self, t: int) -> None:
        """Place the links at their frame-t poses and show frame t's hand."""
        import sapien

        for entity, pose in zip(self.links, self.link_pose[t], strict=True):
            entity.set_pose(sapien.Pose(pose[:3], pose[3:]))
        if self.hands and self._shown_hand != t:
            if self._shown_hand is not None:
                self.hands[self._shown_hand].set_pose(sapien.Pose(_HIDDEN))
            self.hands[t].set_pose(sapien.Pose())
            self._shown_hand = t

    # -- per view ----------------------------------------------------------------------------------------
    def set_camera(self, cam: Camera) -> None:
        """Pose the camera mount and set the colour camera's intrinsics (recreated only when the size changes)."""
        import sapien

        size = (int(cam.width), int(cam.height))
        if self.camera is None or self._camera_size != size:
            if self.camera is not None:
                self.mount.remove_component(self.camera)
            with uint8_color():
                self.camera = sapien.render.RenderCameraComponent(*size)
                self.camera.name = "rgb"
                self.mount.add_component(self.camera)
            self._camera_size = size
        k = cam.intrinsics
        self.camera.set_perspective_parameters(
            float(cam.near), float(cam.far), k[0, 0], k[1, 1], k[0, 2], k[1, 2], float(k[0, 1])
        )
        self.mount.set_pose(sapien.Pose(cam.sapien_pose))
        self._cam = cam

    def randomise(self, rng: np.random.Generator, enabled: bool = True) -> dict[str, Any]:
        """Sample lights, part materials, table and background from `rng`, apply them, and return the values."""
        if not enabled:
            return self.apply_appearance(self.default_appearance())
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.deg2rad(25), np.deg2rad(80))
        key_dir = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        appearance = {
            "key_light": {
                "direction": key_dir,
                "intensity": rng.uniform(1.0, 3.0),
                "color": _tint(rng, 0.15),
            },
            "fill_light": {
                "position": [*(rng.uniform(-1.5, 1.5, 2)), rng.uniform(1.0, 2.5)],
                "intensity": rng.uniform(0.5, 3.0),
                "color": _tint(rng, 0.15),
            },
            "ambient": {"intensity": rng.uniform(0.1, 0.4), "color": _tint(rng, 0.1)},
            "parts": [],
            "table": {
                "color": _random_color(rng, (0.0, 1.0), (0.0, 0.5), (0.2, 0.9)),
                "roughness": rng.uniform(0.4, 1.0),
            },
            "background": _random_color(rng, (0.0, 1.0), (0.0, 0.6), (0.05, 1.0)),
            "hand": {"color": _skin(rng), "roughness": rng.uniform(0.5, 0.9)},
        }
        for bases in self.base_colors:
            part = []
            for base in bases:
                # Jitter the asset's own colour in HSV rather than replacing it: parts keep a plausible look.
                h, s, v = colorsys.rgb_to_hsv(*np.clip(base[:3], 0, 1))
                h = (h + rng.normal(0, 0.08)) % 1.0
                s = float(np.clip(s * rng.uniform(0.6, 1.4), 0, 1))
                v = float(np.clip(v * rng.uniform(0.6, 1.4), 0.05, 1))
                part.append(
                    {
                        "color": list(colorsys.hsv_to_rgb(h, s, v)),
                        "roughness": rng.uniform(0.2, 0.9),
                        "metallic": rng.uniform(0.0, 0.3),
                    }
                )
            appearance["parts"].append(part)
        return self.apply_appearance(appearance)

    def default_appearance(self) -> dict[str, Any]:
        """The fixed appearance used when randomisation is off."""
        return {
            "key_light": {"direction": [-0.3, 0.4, -1.0], "intensity": 2.0, "color": [1.0, 1.0, 1.0]},
            "fill_light": {"position": [1.0, -1.0, 2.0], "intensity": 2.0, "color": [1.0, 1.0, 1.0]},
            "ambient": {"intensity": 0.3, "color": [1.0, 1.0, 1.0]},
            "parts": [
                [{"color": b[:3].tolist(), "roughness": 0.6, "metallic": 0.0} for b in bases]
                for bases in self.base_colors
            ],
            "table": {"color": [0.5, 0.45, 0.4], "roughness": 0.8},
            "background": [0.0, 0.0, 0.0],
            "hand": {"color": [0.8, 0.6, 0.5], "roughness": 0.7},
        }

    def apply_appearance(self, a: dict[str, Any]) -> dict[str, Any]:
        """Set lights and materials from an appearance dict (as `randomise` returns); returns it as plain values."""
        from contactart_data.render.cameras import _plain

        a = _plain(a)
        key = self.key_light
        d = np.asarray(a["key_light"]["direction"], dtype=np.float64)
        key.entity.set_pose(_direction_pose(d / np.linalg.norm(d)))
        key.color = (np.asarray(a["key_light"]["color"]) * a["key_light"]["intensity"]).tolist()
        import sapien

        self.fill_light.entity.set_pose(sapien.Pose(a["fill_light"]["position"]))
        self.fill_light.color = (np.asarray(a["fill_light"]["color"]) * a["fill_light"]["intensity"]).tolist()
        self.scene.ambient_light = (np.asarray(a["ambient"]["color"]) * a["ambient"]["intensity"]).tolist()
        for mats, params in zip(self.materials, a["parts"], strict=True):
            for mat, p in zip(mats, params, strict=True):
                mat.base_color = [*p["color"], 1.0]
                mat.roughness = p["roughness"]
                mat.metallic = p["metallic"]
        self.table_material.base_color = [*a["table"]["color"], 1.0]
        self.table_material.roughness = a["table"]["roughness"]
        if self.hand_material is not None:
            self.hand_material.base_color = [*a["hand"]["color"], 1.0]
            self.hand_material.roughness = a["hand"]["roughness"]
        bg = np.asarray(a["background"], dtype=np.float64)
        self._background = np.round(bg * 255).astype(np.uint8) if np.any(bg > 0) else None
        return a

    # -- pictures ----------------------------------------------------------------------------------------
    def render_frame(
        self, t: int, stereo_rng: np.random.Generator | None = None, keep_ir: bool = False
    ) -> Frame:
        """Render frame t with the current camera: RGB, clean depth, labels and (with a sensor) stereo depth."""
        w, h = self._require_camera()
        frame = Frame(np.empty((h, w, 3), np.uint8), np.empty((h, w), np.float32), np.empty((h, w), np.int16))
        self._submit(t)
        self._convert(self._read(timed=True), frame.rgb, frame.depth, frame.segmentation)
        if self.sensor is not None:
            frame.stereo = self.sensor.capture(self._cam.intrinsics, self._camera_size, stereo_rng, keep_ir=keep_ir)
        return frame

    def render_frames(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        segmentation: np.ndarray,
        stereo_rng: np.random.Generator | None = None,
        keep_ir: bool = False,
        on_frame: Callable[[], None] | None = None,
        writer_busy: Callable[[], bool] | None = None,
    ) -> list[dict[str, np.ndarray]]:
        """Render every frame with the current camera into [T, H, W(, 3)] arrays; returns the stereo outputs.

        Without a sensor, frame t+1 is submitted before frame t is converted, so lavapipe rasterises while
        numpy converts (the sensor's IR cameras need the scene at frame t, so with one it runs in order).
        `writer_busy` tells whether another thread has work; see `_await_render`."""
        self._require_camera()
        n = self.n_frames
        stereo: list[dict[str, np.ndarray]] = []
        if n == 0:
            return stereo
        self._submit(0)
        for t in range(n):
            slept = self._await_render(writer_busy)
            raw = self._read(timed=not slept)
            if self.sensor is None and t + 1 < n:
                self._submit(t + 1)
            self._convert(raw, rgb[t], depth[t], segmentation[t])
            if self.sensor is not None:
                stereo.append(
                    self.sensor.capture(self._cam.intrinsics, self._camera_size, stereo_rng, keep_ir=keep_ir)
                )
                if t + 1 < n:
                    self._submit(t + 1)
            if on_frame is not None:
                on_frame()
        return stereo

    def _await_render(self, writer_busy: Callable[[], bool] | None) -> bool:
        # SAPIEN's get_picture holds the GIL while it waits for the frame (a sleeping thread saw 29 ms gaps,
        # docs/render.md), which starves a writer thread. While one has work, sleep through most of the
        # expected render time first; the estimate comes from frames read without sleeping.
        # Returns whether it slept (such a frame's wait says nothing about the render time).
        if writer_busy is None or not self._render_times or not writer_busy():
            return False
        expected = RENDER_SLEEP_SHARE * float(np.median(self._render_times))
        remaining = expected - (time.perf_counter() - self._submitted_at)
        if remaining > 0:
            time.sleep(remaining)
        return True

    def _require_camera(self) -> tuple[int, int]:
        if self.camera is None or self._camera_size is None:
            raise ContactArtError("set_camera() before rendering")
        return self._camera_size

    def _submit(self, t: int) -> None:
        # take_picture only queues the frame; get_picture waits for it.
        self.set_frame(t)
        self.scene.update_render()
        self.camera.take_picture()
        self._submitted_at = time.perf_counter()

    def _read(self, timed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(colour, depth buffer or camera-space position, segmentation ids) of the last submitted frame.

        `timed`: keep this frame's submit-to-colour time for the render-time estimate."""
        color = self.camera.get_picture("Color")
        if timed:
            self._render_times.append(time.perf_counter() - self._submitted_at)
            del self._render_times[:-8]
        # The ray tracer has no depth buffer: camera-space position instead (OpenGL axes, -z forward).
        zbuf = self.camera.get_picture("Position" if self.shader == "rt" else "GbufferDepth")
        # Actor-level ids: the minimal shader packs them with integer-mm positions, the others in Segmentation.
        if self.shader == "minimal":
            ids = self.camera.get_picture("PositionSegmentation")[..., 3]
        else:
            ids = self.camera.get_picture("Segmentation")[..., 1]
        return color, zbuf, ids

    def _convert(self, raw, rgb: np.ndarray, depth: np.ndarray, segmentation: np.ndarray) -> None:
        """Fill one frame's output images from its raw pictures, in place (OpenCV and numpy `out=`: no temporaries)."""
        import cv2

        color, zbuf, ids = raw
        if self.shader == "rt":
            np.negative(zbuf[..., 2], out=depth)
            miss = depth <= 0
            np.copyto(depth, 0.0, where=miss)
        else:
            miss = linear_depth_into(zbuf.reshape(depth.shape), self._cam.near, self._cam.far, depth)
        if color.dtype == np.uint8:
            _filled(rgb, cv2.cvtColor(color, cv2.COLOR_RGBA2RGB, dst=rgb))
        else:
            rgb[...] = _to_uint8(color[..., :3])
        if self._background is not None:
            _filled(rgb, cv2.copyTo(self._background_image(rgb.shape), miss.view(np.uint8), rgb))
        # Ids beyond the table map to the last entry, which is background.
        np.take(self._lut, ids, mode="clip", out=segmentation)

    def _background_image(self, shape: tuple[int, ...]) -> np.ndarray:
        key = (shape, self._background.tobytes())
        if self._background_cache is None or self._background_cache[0] != key:
            self._background_cache = (key, np.broadcast_to(self._background, shape).copy())
        return self._background_cache[1]


def _filled(out: np.ndarray, result: np.ndarray) -> None:
    # OpenCV writes into `dst` when it fits (contiguous, right size and type) and otherwise returns a new array.
    if not np.may_share_memory(out, result):
        out[...] = result


def _direction_pose(direction: np.ndarray):
    """Pose whose +x points along `direction` (SAPIEN lights shine along their entity's +x)."""
    import sapien

    from contactart_data.conventions.camera import look_at

    return sapien.Pose(look_at(np.zeros(3), direction))


def _tint(rng: np.random.Generator, amount: float) -> list[float]:
    c = 1.0 + rng.uniform(-amount, amount, 3)
    return (c / c.max()).tolist()


def _random_color(rng: np.random.Generator, h: tuple, s: tuple, v: tuple) -> list[float]:
    return list(colorsys.hsv_to_rgb(rng.uniform(*h), rng.uniform(*s), rng.uniform(*v)))


def _skin(rng: np.random.Generator) -> list[float]:
    # Skin tones: hue 0.03-0.10, moderate saturation, wide value range.
    return list(colorsys.hsv_to_rgb(rng.uniform(0.03, 0.1), rng.uniform(0.25, 0.6), rng.uniform(0.3, 0.95)))
