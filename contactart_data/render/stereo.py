"""Active stereo depth on CPU: a D415-like rig of two IR cameras and a pattern projector, matched with OpenCV.

SAPIEN's `sapien.sensor.StereoDepthSensor` needs CUDA, so the rig is built from SAPIEN parts (two
`RenderCameraComponent`s and one `RenderTexturedLightComponent` with the D415 dot pattern) and the depth
is computed with OpenCV's semi-global matching (after Zhang et al. 2022, "Close the Optical Sensing Domain
Gap by Physics-Grounded Active Stereo Sensor Simulation"). See docs/stereo.md for the design and numbers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from contactart_data.conventions.camera import FAR, NEAR, SAPIEN_FROM_OPENCV, intrinsics_matrix
from contactart_data.errors import ContactArtError

# D415 IR imagers: 1280x720 at f = 920 px; offsets along the RGB camera's SAPIEN +y (left), from SAPIEN's config.
D415_IR_SIZE = (1280, 720)
D415_IR_FOCAL = 920.0
D415_OFFSET_LEFT = -0.0175
D415_OFFSET_RIGHT = -0.0720
# The D415's depth modes (width -> height); other widths get 16:9.
_D415_MODES = {1280: 720, 848: 480, 640: 480, 480: 270, 424: 240, 212: 120}
# SAPIEN's IR mode sets the projector colour to 100 (red channel = IR); see docs/stereo.md for the power.
_PROJECTOR_UNIT = 100.0


def d415_pattern_path() -> Path:
    """The D415 projector dot pattern shipped in the sapien wheel."""
    import sapien

    path = Path(sapien.__file__).parent / "sensor" / "assets" / "patterns" / "d415.png"
    if not path.is_file():
        raise ContactArtError(f"D415 pattern not found at {path} (sapien wheel incomplete?)")
    return path


@dataclass(frozen=True)
class MatcherConfig:
    """OpenCV StereoSGBM parameters (P1/P2 per pixel of the block, as OpenCV takes them)."""

    num_disparities: int = 128
    block_size: int = 5
    p1: int = 200
    p2: int = 800
    uniqueness: int = 10
    disp12_max_diff: int = 1
    speckle_window: int = 100
    speckle_range: int = 2
    median: int = 3
    mode: str = "sgbm3way"  # sgbm3way | sgbm | hh

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values."""
        return dataclasses.asdict(self)


# Two matcher presets, both measured in docs/stereo.md. "fast" is the default: it is what the accuracy and
# speed numbers in the issue were met with. "d415" follows the D415/SAPIEN matcher settings (7x7 window,
# P1 = 8 and P2 = 32 scaled by the window area as OpenCV expects, uniqueness 15, LR check, 3x3 median).
# OpenCV's SGBM has no census/Hamming cost, so the 7x7 census becomes a 7x7 block of Birchfield-Tomasi costs.
MATCHERS: dict[str, MatcherConfig] = {
    "fast": MatcherConfig(),
    "d415": MatcherConfig(block_size=7, p1=8 * 49, p2=32 * 49, uniqueness=15),
}


@dataclass(frozen=True)
class StereoConfig:
    """An active stereo sensor: IR imagers, baseline, projector, noise and matcher (defaults: D415 at 848x480)."""

    name: str = "d415"
    ir_width: int = 848
    ir_height: int = 480
    ir_focal: float = D415_IR_FOCAL * 848 / 1280  # 609.5 px: the D415's 920 px at 848 wide
    offset_left: float = D415_OFFSET_LEFT  # m along the RGB camera's SAPIEN +y (left)
    offset_right: float = D415_OFFSET_RIGHT
    projector_offset: float = 0.0  # m along +y; SAPIEN's D415 config puts the projector at the RGB camera
    projector_fov: float = 1.57  # rad, SAPIEN's D415 value
    projector_power: float = 0.25  # x SAPIEN's IR intensity (100); 1.0 saturated 8% of IR pixels here
    ambient_ir: float = 0.05  # fraction of the visible lights that leaks into the IR band
    min_depth: float = 0.2
    max_depth: float = 10.0
    blur_sigma: float = 0.0  # px, optical blur of the IR lenses (Gaussian)
    speckle_shape: float = 1333.33  # Gamma shape of multiplicative speckle (mean 1); 0 turns speckle off
    thermal_sigma: float = 0.25  # additive Gaussian noise, in 8-bit grey levels
    gamma: float = 2.2  # IR images are stored as 8-bit after display gamma, like SAPIEN's Color output
    matcher: MatcherConfig = field(default_factory=MatcherConfig)

    @property
    def baseline(self) -> float:
        """Distance between the IR imagers in metres."""
        return abs(self.offset_left - self.offset_right)

    @property
    def ir_intrinsics(self) -> np.ndarray:
        """3x3 intrinsics of both IR imagers (principal point at the image centre)."""
        return intrinsics_matrix(self.ir_focal, self.ir_focal, self.ir_width / 2, self.ir_height / 2)

    def scaled(self, ir_width: int) -> StereoConfig:
        """The same sensor with IR images `ir_width` wide: focal length scales with the width, the height is the
        D415's for its standard modes (848x480, 424x240, ...) and 9/16 of the width otherwise."""
        ir_width = int(ir_width)
        height = _D415_MODES.get(ir_width, int(round(ir_width * 9 / 16)))
        return dataclasses.replace(
            self, ir_width=ir_width, ir_height=height, ir_focal=self.ir_focal * ir_width / self.ir_width
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values, stored in each view's `sensor` attribute."""
        out = dataclasses.asdict(self)
        out["baseline"] = self.baseline
        out["ir_intrinsics"] = self.ir_intrinsics.tolist()
        return out


def d415(ir_width: int = 848, matcher: str = "fast", **overrides: Any) -> StereoConfig:
    """The D415 preset at `ir_width` (1280, 848, 640, 424, ...), with a named matcher and any overrides."""
    if matcher not in MATCHERS:
        raise ContactArtError(f"unknown stereo matcher {matcher!r}; known: {', '.join(MATCHERS)}")
    cfg = dataclasses.replace(StereoConfig(), matcher=MATCHERS[matcher]).scaled(ir_width)
    return dataclasses.replace(cfg, **overrides)


# --------------------------------------------------------------------------------------------------------
# Image formation: noise and blur on the rendered IR pair


def ir_to_uint8(color: np.ndarray) -> np.ndarray:
    """8-bit IR image from a SAPIEN Color picture (the IR band is the red channel)."""
    red = color[..., 0]
    if red.dtype == np.uint8:
        return red.copy()
    return np.clip(red * 255.0 + 0.5, 0, 255).astype(np.uint8)


def apply_ir_noise(img: np.ndarray, cfg: StereoConfig, rng: np.random.Generator) -> np.ndarray:
    """Optical blur, multiplicative Gamma speckle and additive thermal noise, as SAPIEN's simsense does."""
    out = img.astype(np.float32)
    if cfg.blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), cfg.blur_sigma)
    if cfg.speckle_shape > 0:
        # Gamma(k, 1/k) with k = 1333 is Normal(1, 1/sqrt(k)) to within a skew of 2/sqrt(k) = 0.05, and normal
        # samples cost a fifth of gamma ones; small shapes (strong speckle) keep the exact gamma.
        if cfg.speckle_shape >= 100:
            speckle = rng.standard_normal(out.shape, dtype=np.float32)
            speckle *= np.float32(1.0 / np.sqrt(cfg.speckle_shape))
            speckle += np.float32(1.0)
        else:
            speckle = rng.gamma(cfg.speckle_shape, 1.0 / cfg.speckle_shape, size=out.shape).astype(np.float32)
        out *= speckle
    if cfg.thermal_sigma > 0:
        thermal = rng.standard_normal(out.shape, dtype=np.float32)
        thermal *= np.float32(cfg.thermal_sigma)
        out += thermal
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------
# Matching


def _matcher(cfg: MatcherConfig) -> cv2.StereoSGBM:
    modes = {
        "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
        "hh": cv2.STEREO_SGBM_MODE_HH,
    }
    if cfg.mode not in modes:
        raise ContactArtError(f"unknown SGBM mode {cfg.mode!r}; known: {', '.join(modes)}")
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=cfg.num_disparities,
        blockSize=cfg.block_size,
        P1=cfg.p1,
        P2=cfg.p2,
        uniquenessRatio=cfg.uniqueness,
        disp12MaxDiff=cfg.disp12_max_diff,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=modes[cfg.mode],
    )


def match_disparity(left: np.ndarray, right: np.ndarray, cfg: MatcherConfig) -> np.ndarray:
    """Disparity [H, W] in pixels of a rectified 8-bit pair (left reference); 0 where invalid."""
    if left.shape != right.shape or left.dtype != np.uint8:
        raise ContactArtError(
            f"IR pair must be two uint8 images of one shape, got {left.shape} and {right.shape}"
        )
    n = cfg.num_disparities
    # Pad on the left so that pixels near the left border can still find matches up to n pixels away.
    left_p = cv2.copyMakeBorder(left, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
    right_p = cv2.copyMakeBorder(right, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
    raw = _matcher(cfg).compute(left_p, right_p)[:, n:]
    disp = raw.astype(np.float32) / 16.0
    disp[raw <= 0] = 0.0
    if cfg.median > 1:
        # Median on the disparity removes isolated outliers; a pixel stays invalid if it was invalid.
        med = cv2.medianBlur(disp, cfg.median)
        disp = np.where(disp > 0, med, 0.0).astype(np.float32)
    return disp


def disparity_to_depth(disp: np.ndarray, focal: float, baseline: float, lo: float, hi: float) -> np.ndarray:
    """Metric z-depth from disparity (0 where invalid or outside [lo, hi))."""
    with np.errstate(divide="ignore"):
        depth = np.where(disp > 0, focal * baseline / np.maximum(disp, 1e-6), 0.0).astype(np.float32)
    depth[(depth < lo) | (depth >= hi)] = 0.0
    return depth


def register_depth(
    depth: np.ndarray,
    k_src: np.ndarray,
    k_dst: np.ndarray,
    dst_from_src: np.ndarray,
    size: tuple[int, int],
    fill_holes: bool = True,
) -> np.ndarray:
    """Reproject a z-depth image into another camera (OpenCV frames): z-buffered splat, 0 where nothing lands."""
    width, height = size
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float32)
    # A source pixel covers about `scale` target pixels across: splat n x n sub-samples of it so that a finer
    # target gets no regular pattern of holes (n = 1 for the default 848-wide IR into 640x480, scale 1.006).
    scale = max(k_dst[0, 0] / k_src[0, 0], k_dst[1, 1] / k_src[1, 1])
    n = max(1, int(np.ceil(scale - 0.05)))
    r, t = dst_from_src[:3, :3].astype(np.float32), dst_from_src[:3, 3].astype(np.float32)
    flat = np.full(width * height, np.inf, dtype=np.float32)
    for sy in range(n):
        for sx in range(n):
            du, dv = (sx + 0.5) / n, (sy + 0.5) / n
            x = (u.astype(np.float32) + np.float32(du) - np.float32(k_src[0, 2])) * (
                z / np.float32(k_src[0, 0])
            )
            y = (v.astype(np.float32) + np.float32(dv) - np.float32(k_src[1, 2])) * (
                z / np.float32(k_src[1, 1])
            )
            # Written out per component: a [N,3] @ [3,3] matmul went through BLAS threads and cost 10x more.
            xd = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + t[0]
            yd = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + t[1]
            zd = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + t[2]
            keep = zd > 1e-6
            xd, yd, zd = xd[keep], yd[keep], zd[keep]
            ud = np.floor(xd / zd * np.float32(k_dst[0, 0]) + np.float32(k_dst[0, 2])).astype(np.int64)
            vd = np.floor(yd / zd * np.float32(k_dst[1, 1]) + np.float32(k_dst[1, 2])).astype(np.int64)
            inside = (ud >= 0) & (ud < width) & (vd >= 0) & (vd < height)
            np.minimum.at(flat, vd[inside] * width + ud[inside], zd[inside])
    out = flat.reshape(height, width)
    out[~np.isfinite(out)] = 0.0
    if fill_holes:
        # Splatting onto a grid a little finer than the source (the default 848-wide IR into 640x480 is 1.006x)
        # leaves an empty row or column every ~1/(scale-1) pixels. Fill a hole when at least 6 of its 8
        # neighbours are valid; one pass at 5 closes the plus-shaped hole where an empty row crosses an empty
        # column. Occlusion gaps 2+ pixels wide (at most 3 valid neighbours) stay invalid.
        kernel = np.ones((3, 3), np.uint8)
        for need in (6, 5, 6):
            valid = (out > 0).astype(np.float32)
            count = cv2.boxFilter(valid, -1, (3, 3), normalize=False) - valid
            big = np.where(out > 0, out, np.float32(1e9))
            nearest = cv2.erode(big, kernel)
            hole = (out == 0) & (count >= need) & (nearest < 1e9)
            out[hole] = nearest[hole]
    return out


# --------------------------------------------------------------------------------------------------------
# The rig in a SAPIEN scene


def rgb_from_offset(offset_y: float) -> np.ndarray:
    """RGB-from-IR 4x4 (OpenCV frames) of an IR camera offset by `offset_y` along the mount's SAPIEN +y."""
    t = np.eye(4)
    # Mount +y (SAPIEN, left) is OpenCV -x: an offset of dy along +y puts the IR camera at x = -dy.
    t[:3, 3] = SAPIEN_FROM_OPENCV.T @ np.array([0.0, offset_y, 0.0])
    return t


def _offset_pose(offset_y: float):
    import sapien

    return sapien.Pose([0.0, float(offset_y), 0.0])


class ActiveStereoSensor:
    """Two IR cameras and a pattern projector mounted on `mount` (an entity posed like the RGB camera)."""

    def __init__(self, scene, mount, config: StereoConfig | None = None):
        import sapien

        self.scene = scene
        self.mount = mount
        self.config = cfg = config or d415()
        k = cfg.ir_intrinsics
        self.cameras = []
        for name, offset in (("ir_left", cfg.offset_left), ("ir_right", cfg.offset_right)):
            cam = sapien.render.RenderCameraComponent(cfg.ir_width, cfg.ir_height)
            cam.name = name
            cam.local_pose = _offset_pose(offset)
            cam.set_perspective_parameters(NEAR, FAR, k[0, 0], k[1, 1], k[0, 2], k[1, 2], 0.0)
            mount.add_component(cam)
            self.cameras.append(cam)
        for comp in _textured_lights(scene):
            raise ContactArtError(f"scene already holds a textured light ({comp.name}); only one is allowed")
        self.light = sapien.render.RenderTexturedLightComponent()
        self.light.name = "ir_projector"
        self.light.color = [0.0, 0.0, 0.0]
        self.light.inner_fov = cfg.projector_fov
        self.light.outer_fov = cfg.projector_fov
        self.light.texture = sapien.render.RenderTexture2D(str(d415_pattern_path()))
        self.light.local_pose = _offset_pose(cfg.projector_offset)
        self.light.shadow = True
        mount.add_component(self.light)

    # -- geometry ------------------------------------------------------------------------------------------
    def rgb_from_left(self) -> np.ndarray:
        """4x4 transform from the left IR camera's OpenCV frame to the RGB (mount) camera's OpenCV frame."""
        return rgb_from_offset(self.config.offset_left)

    def rgb_from_right(self) -> np.ndarray:
        """4x4 transform from the right IR camera's OpenCV frame to the RGB camera's OpenCV frame."""
        return rgb_from_offset(self.config.offset_right)

    # -- capture -------------------------------------------------------------------------------------------
    def capture_ir(self, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Render the IR pair in IR mode (visible lights dimmed, projector on) and add sensor noise."""
        saved = _dim_visible_lights(self.scene, self.config.ambient_ir)
        try:
            self.light.color = [_PROJECTOR_UNIT * self.config.projector_power, 0.0, 0.0]
            self.scene.update_render()
            for cam in self.cameras:
                cam.take_picture()
            left, right = (ir_to_uint8(cam.get_picture("Color")) for cam in self.cameras)
        finally:
            self.light.color = [0.0, 0.0, 0.0]
            _restore_lights(self.scene, saved)
        if rng is not None:
            left, right = apply_ir_noise(left, self.config, rng), apply_ir_noise(right, self.config, rng)
        return left, right

    def depth_from_ir(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Depth in the left IR camera's frame from an IR pair (0 invalid)."""
        cfg = self.config
        disp = match_disparity(left, right, cfg.matcher)
        return disparity_to_depth(disp, cfg.ir_focal, cfg.baseline, cfg.min_depth, cfg.max_depth)

    def capture(
        self,
        k_rgb: np.ndarray,
        size: tuple[int, int],
        rng: np.random.Generator | None = None,
        keep_ir: bool = False,
    ) -> dict[str, np.ndarray]:
        """Render the IR pair, match and register into the RGB camera of intrinsics `k_rgb` and (width, height)."""
        left, right = self.capture_ir(rng)
        depth_ir = self.depth_from_ir(left, right)
        out = {
            "stereo_depth": register_depth(
                depth_ir, self.config.ir_intrinsics, k_rgb, self.rgb_from_left(), size
            )
        }
        if keep_ir:
            out["ir_left"], out["ir_right"] = left, right
        return out


def _textured_lights(scene) -> list:
    import sapien

    found = []
    for entity in scene.entities:
        for comp in entity.components:
            if isinstance(comp, sapien.render.RenderTexturedLightComponent):
                found.append(comp)
    return found


def _dim_visible_lights(scene, factor: float) -> list:
    """Scale every light but the projector (and the ambient) by `factor`; return what to restore."""
    import sapien

    saved = [("ambient", None, np.asarray(scene.ambient_light, dtype=np.float32).copy())]
    scene.ambient_light = (saved[0][2] * factor).tolist()
    for entity in scene.entities:
        for comp in entity.components:
            if isinstance(comp, sapien.render.RenderLightComponent) and not isinstance(
                comp, sapien.render.RenderTexturedLightComponent
            ):
                color = np.asarray(comp.color, dtype=np.float32).copy()
                saved.append(("light", comp, color))
                comp.color = (color * factor).tolist()
    return saved


def _restore_lights(scene, saved: list) -> None:
    for kind, comp, color in saved:
        if kind == "ambient":
            scene.ambient_light = color.tolist()
        else:
            comp.color = color.tolist()
