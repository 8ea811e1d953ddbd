"""The five procedural categories: seeded shape parameters and the parts they build.

Each category has `sample_<name>(rng) -> params` and `build_<name>(params) -> Spec`. Geometry is built in a
body frame with +z up and +x toward the front (the side the user opens from); `procedural` then moves the
origin to the bottom centre of the closed object's box. Lengths in metres, angles in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from contactart_data.assets.mesh import Prim, bounds
from contactart_data.conventions.frames import make_pose

# Small clearances between parts that move relative to each other, so nothing starts in contact.
GAP = 0.002


@dataclass
class Part:
    """One link: its role, prims in the link frame, and its grasp region (kind, box prim, approach) if it moves."""

    name: str
    role: str
    prims: list[Prim]
    target: tuple[str, Prim, tuple[float, float, float]] | None = None


@dataclass
class JointSpec:
    """A joint of a spec; origin is a translation in the parent link frame."""

    name: str
    type: str
    parent: str
    child: str
    origin: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float


@dataclass
class Spec:
    """A procedural instance before writing: parts (the first is the root), joints, materials."""

    parts: list[Part]
    joints: list[JointSpec]
    materials: dict[str, tuple[float, float, float]] = field(default_factory=dict)


def _u(rng: np.random.Generator, lo: float, hi: float, nd: int = 4) -> float:
    return round(float(rng.uniform(lo, hi)), nd)


def _choice(rng: np.random.Generator, options: list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _colour(
    rng: np.random.Generator, palette: list[tuple[float, float, float]], jitter: float = 0.05
) -> list[float]:
    base = np.array(palette[int(rng.integers(len(palette)))])
    return [round(float(v), 3) for v in np.clip(base + rng.uniform(-jitter, jitter, 3), 0.0, 1.0)]


def _box(lo, hi, material: str) -> Prim:
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return Prim(tuple(((lo + hi) / 2).tolist()), tuple((hi - lo).tolist()), material)


def handle(
    style: str, face_x: float, cy: float, cz: float, length: float, along: str, standoff: float, thick: float
) -> tuple[list[Prim], Prim]:
    """A handle on a front face at x = face_x: 'bar' (bar on two posts), 'knob' (mushroom) or 'grip' (flat pull).

    Returns the prims and the grasp region (the bar, knob or ledge)."""
    a = 1 if along == "y" else 2
    if style == "knob":
        # A mushroom knob: a neck and a wider head, so fingers can hook behind the head.
        radius = min(length / 2, 0.022)
        neck = Prim((face_x + standoff / 2, cy, cz), (standoff, radius, radius), "handle", "cyl", "x")
        head = Prim((face_x + standoff + thick / 2, cy, cz), (thick, 2 * radius, 2 * radius), "handle", "cyl", "x")
        # The two cylinders touch without overlapping, so the link mesh stays a set of disjoint closed surfaces.
        return [neck, head], head
    flat = style == "grip"
    if flat:
        # A flat pull: a wide, thin plate on two posts, with a finger gap between plate and face.
        depth, height = max(0.5 * thick, 0.005), max(2.0 * thick, 0.024)
    else:
        depth, height = thick, thick
    bar_size = [depth, height, height]
    bar_size[a] = length
    bar = Prim((face_x + standoff + depth / 2, cy, cz), tuple(bar_size), "handle")
    prims = [bar]
    for sign in (-1, 1):
        c = [face_x + standoff / 2 - 0.0005, cy, cz]
        c[a] += sign * (length / 2 - thick / 2)
        prims.append(Prim(tuple(c), (standoff + 0.001, thick * 0.8, thick * 0.8), "handle"))
    return prims, bar


BODY_COLOURS = [
    (0.82, 0.82, 0.80),
    (0.25, 0.25, 0.27),
    (0.55, 0.58, 0.62),
    (0.70, 0.55, 0.38),
    (0.30, 0.42, 0.55),
    (0.62, 0.20, 0.18),
]
HANDLE_COLOURS = [(0.75, 0.75, 0.78), (0.12, 0.12, 0.12), (0.70, 0.58, 0.30)]


# --------------------------------------------------------------------------------------------------- laptop
def sample_laptop(rng: np.random.Generator) -> dict:
    """Shape parameters of one laptop instance."""
    return {
        "width": _u(rng, 0.28, 0.40),
        "depth": _u(rng, 0.19, 0.27),
        "base_thickness": _u(rng, 0.012, 0.024),
        "lid_thickness": _u(rng, 0.005, 0.011),
        "lid_margin": _u(rng, 0.0, 0.006),
        "lid_gap": _u(rng, 0.0015, 0.0025),
        "foot_height": _u(rng, 0.002, 0.006),
        "open_limit": _u(rng, 1.85, 2.30),
        "keyboard_depth_ratio": _u(rng, 0.35, 0.50),
        "touchpad_width_ratio": _u(rng, 0.25, 0.40),
        "colour": _colour(rng, BODY_COLOURS),
    }


def build_laptop(p: dict) -> Spec:
    """Parts and joints of a laptop from its parameters."""
    w, d, bt, fh = p["width"], p["depth"], p["base_thickness"], p["foot_height"]
    top = fh + bt
    base = [_box((-d / 2, -w / 2, fh), (d / 2, w / 2, top), "body")]
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (d / 2 - 0.025), sy * (w / 2 - 0.025))
            base.append(_box((c[0] - 0.01, c[1] - 0.01, 0.0), (c[0] + 0.01, c[1] + 0.01, fh + 0.001), "dark"))
    kd = p["keyboard_depth_ratio"] * d
    base.append(
        _box((-d / 2 + 0.02, -0.42 * w, top - 0.001), (-d / 2 + 0.02 + kd, 0.42 * w, top + 0.0005), "dark")
    )
    tw, td = p["touchpad_width_ratio"] * w, 0.28 * d
    base.append(
        _box((d / 2 - 0.015 - td, -tw / 2, top - 0.001), (d / 2 - 0.015, tw / 2, top + 0.0003), "accent")
    )
    lm, lt = p["lid_margin"], p["lid_thickness"]
    ld, lw = d - lm, w / 2 - lm
    lid = [
        _box((0.0, -lw, 0.0), (ld, lw, lt), "body"),
        _box((0.012, -lw + 0.012, -0.0005), (ld - 0.012, lw - 0.012, 0.001), "glass"),
    ]
    edge = _box((ld - 0.02, -0.25 * 2 * lw, 0.0), (ld, 0.25 * 2 * lw, lt), "body")
    parts = [Part("base", "base", base), Part("lid", "lid", lid, ("lid_edge", edge, (-1.0, 0.0, 0.0)))]
    joints = [
        JointSpec(
            "lid_hinge",
            "revolute",
            "base",
            "lid",
            (-d / 2, 0.0, top + p["lid_gap"]),
            (0.0, -1.0, 0.0),
            0.0,
            p["open_limit"],
        )
    ]
    mats = {
        "body": tuple(p["colour"]),
        "dark": (0.08, 0.08, 0.09),
        "glass": (0.05, 0.07, 0.12),
        "accent": (0.35, 0.35, 0.37),
    }
    return Spec(parts, joints, mats)


# --------------------------------------------------------------------------------------------------- drawer
def sample_drawer(rng: np.random.Generator) -> dict:
    """Shape parameters of one drawer instance."""
    return {
        "num_drawers": int(rng.integers(1, 5)),
        "width": _u(rng, 0.40, 0.80),
        "depth": _u(rng, 0.35, 0.55),
        "slot_height": _u(rng, 0.12, 0.22),
        "wall_thickness": _u(rng, 0.012, 0.022),
        "front_thickness": _u(rng, 0.015, 0.025),
        "plinth_height": _u(rng, 0.0, 0.06),
        "front_gap": _u(rng, 0.002, 0.004),
        "handle_style": _choice(rng, ["bar", "knob", "grip"]),
        "handle_length_ratio": _u(rng, 0.25, 0.5),
        "handle_standoff": _u(rng, 0.025, 0.04),
        "handle_thickness": _u(rng, 0.010, 0.016),
        "travel_ratio": _u(rng, 0.6, 0.85),
        "colour": _colour(rng, BODY_COLOURS),
        "front_colour": _colour(rng, BODY_COLOURS),
        "handle_colour": _colour(rng, HANDLE_COLOURS),
    }


def build_drawer(p: dict) -> Spec:
    """Parts and joints of a drawer from its parameters."""
    n, w, d, s, t = p["num_drawers"], p["width"], p["depth"], p["slot_height"], p["wall_thickness"]
    pl, tf, g = p["plinth_height"], p["front_thickness"], p["front_gap"]
    h = pl + 2 * t + n * s + (n - 1) * t
    body = [
        _box((-d / 2, -w / 2, pl), (d / 2, w / 2, pl + t), "body"),
        _box((-d / 2, -w / 2, h - t), (d / 2, w / 2, h), "body"),
        _box((-d / 2, -w / 2, pl + t), (d / 2, -w / 2 + t, h - t), "body"),
        _box((-d / 2, w / 2 - t, pl + t), (d / 2, w / 2, h - t), "body"),
        _box((-d / 2, -w / 2 + t, pl + t), (-d / 2 + t, w / 2 - t, h - t), "body"),
    ]
    if pl > 0.005:
        body.append(
            _box((-d / 2 + 0.02, -w / 2 + 0.02, 0.0), (d / 2 - 0.04, w / 2 - 0.02, pl + 0.001), "dark")
        )
    parts, joints = [Part("base", "base", body)], []
    di = d - t - 0.012
    wi = w - 2 * t - 0.008
    for i in range(n):
        z0 = pl + t + i * (s + t)
        if i:
            body.append(_box((-d / 2 + t, -w / 2 + t, z0 - t), (d / 2, w / 2 - t, z0), "body"))
        hi = s - 0.008
        fz = s / 2 + t / 2 - g
        prims = [
            _box((GAP / 2, -w / 2 + g, -fz), (GAP / 2 + tf, w / 2 - g, fz), "front"),
            _box((-di, -wi / 2, -hi / 2), (GAP / 2, wi / 2, -hi / 2 + 0.01), "front"),
            _box((-di, -wi / 2, -hi / 2 + 0.01), (GAP / 2, -wi / 2 + 0.01, hi * 0.3), "front"),
            _box((-di, wi / 2 - 0.01, -hi / 2 + 0.01), (GAP / 2, wi / 2, hi * 0.3), "front"),
            _box((-di, -wi / 2 + 0.01, -hi / 2 + 0.01), (-di + 0.01, wi / 2 - 0.01, hi * 0.3), "front"),
        ]
        hp, grasp = handle(
            p["handle_style"],
            GAP / 2 + tf,
            0.0,
            0.0,
            p["handle_length_ratio"] * w,
            "y",
            p["handle_standoff"],
            p["handle_thickness"],
        )
        name = f"drawer_{i}"
        parts.append(Part(name, "drawer", prims + hp, ("handle", grasp, (-1.0, 0.0, 0.0))))
        joints.append(
            JointSpec(
                f"{name}_slide",
                "prismatic",
                "base",
                name,
                (d / 2, 0.0, z0 + s / 2),
                (1.0, 0.0, 0.0),
                0.0,
                round(p["travel_ratio"] * di, 4),
            )
        )
    mats = {
        "body": tuple(p["colour"]),
        "front": tuple(p["front_colour"]),
        "handle": tuple(p["handle_colour"]),
        "dark": (0.1, 0.1, 0.1),
    }
    return Spec(parts, joints, mats)


# ----------------------------------------------------------------------------------------------------- safe
def sample_safe(rng: np.random.Generator) -> dict:
    """Shape parameters of one safe instance."""
    return {
        "width": _u(rng, 0.35, 0.60),
        "depth": _u(rng, 0.35, 0.55),
        "height": _u(rng, 0.30, 0.60),
        "wall_thickness": _u(rng, 0.03, 0.06),
        "door_thickness": _u(rng, 0.03, 0.06),
        "hinge_side": _choice(rng, ["left", "right"]),
        "handle_style": _choice(rng, ["bar", "knob", "grip"]),
        "handle_length": _u(rng, 0.08, 0.18),
        "handle_height_ratio": _u(rng, 0.35, 0.65),
        "handle_standoff": _u(rng, 0.03, 0.045),
        "dial_radius": _u(rng, 0.025, 0.045),
        "foot_height": _u(rng, 0.0, 0.03),
        "open_limit": _u(rng, 1.6, 2.0),
        "colour": _colour(rng, BODY_COLOURS),
        "handle_colour": _colour(rng, HANDLE_COLOURS),
    }


def build_safe(p: dict) -> Spec:
    """Parts and joints of a safe from its parameters."""
    w, d, t, fh = p["width"], p["depth"], p["wall_thickness"], p["foot_height"]
    h = fh + p["height"]
    body = [
        _box((-d / 2, -w / 2, fh), (d / 2, w / 2, fh + t), "body"),
        _box((-d / 2, -w / 2, h - t), (d / 2, w / 2, h), "body"),
        _box((-d / 2, -w / 2, fh + t), (d / 2, -w / 2 + t, h - t), "body"),
        _box((-d / 2, w / 2 - t, fh + t), (d / 2, w / 2, h - t), "body"),
        _box((-d / 2, -w / 2 + t, fh + t), (-d / 2 + t, w / 2 - t, h - t), "body"),
    ]
    if fh > 0.003:
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = (sx * (d / 2 - 0.04), sy * (w / 2 - 0.04))
                body.append(
                    _box((c[0] - 0.025, c[1] - 0.025, 0.0), (c[0] + 0.025, c[1] + 0.025, fh + 0.001), "dark")
                )
    # Viewer at +x looking toward -x has +y on the right: a "right" hinge sits at y = +w/2.
    side = 1.0 if p["hinge_side"] == "right" else -1.0
    td, dh = p["door_thickness"], h - fh
    lo_y, hi_y = (-(w - GAP), 0.0) if side > 0 else (0.0, w - GAP)
    door = [_box((0.0, lo_y, GAP), (td, hi_y, dh - GAP), "body")]
    free_y = -side * (w - 0.06)
    hp, grasp = handle(
        p["handle_style"],
        td,
        free_y,
        p["handle_height_ratio"] * dh,
        p["handle_length"],
        "z",
        p["handle_standoff"],
        0.016,
    )
    dial = Prim(
        (td + 0.0065, -side * w * 0.45, 0.72 * dh),
        (0.013, 2 * p["dial_radius"], 2 * p["dial_radius"]),
        "dark",
        "cyl",
        "x",
    )
    parts = [
        Part("base", "base", body),
        Part("door", "door", door + hp + [dial], ("handle", grasp, (-1.0, 0.0, 0.0))),
    ]
    joints = [
        JointSpec(
            "door_hinge",
            "revolute",
            "base",
            "door",
            (d / 2 + GAP, side * w / 2, fh),
            (0.0, 0.0, side),
            0.0,
            p["open_limit"],
        )
    ]
    mats = {"body": tuple(p["colour"]), "handle": tuple(p["handle_colour"]), "dark": (0.08, 0.08, 0.08)}
    return Spec(parts, joints, mats)


# ------------------------------------------------------------------------------------------------ microwave
def sample_microwave(rng: np.random.Generator) -> dict:
    """Shape parameters of one microwave instance."""
    return {
        "width": _u(rng, 0.42, 0.60),
        "depth": _u(rng, 0.30, 0.42),
        "height": _u(rng, 0.24, 0.34),
        "wall_thickness": _u(rng, 0.008, 0.015),
        "door_thickness": _u(rng, 0.02, 0.035),
        "door_width_ratio": _u(rng, 0.68, 0.78),
        "window_margin": _u(rng, 0.03, 0.05),
        "handle_style": _choice(rng, ["bar", "grip"]),
        "handle_length_ratio": _u(rng, 0.5, 0.8),
        "handle_standoff": _u(rng, 0.025, 0.035),
        "num_buttons": int(rng.integers(2, 6)),
        "foot_height": _u(rng, 0.005, 0.015),
        "open_limit": _u(rng, 1.5, 1.9),
        "colour": _colour(rng, BODY_COLOURS),
        "handle_colour": _colour(rng, HANDLE_COLOURS),
    }


def build_microwave(p: dict) -> Spec:
    """Parts and joints of a microwave from its parameters."""
    w, d, t, fh = p["width"], p["depth"], p["wall_thickness"], p["foot_height"]
    h = fh + p["height"]
    dw = round(p["door_width_ratio"] * w, 4)
    split = -w / 2 + dw  # the cavity spans y in [-w/2, split], the control panel the rest
    body = [
        _box((-d / 2, -w / 2, fh), (d / 2, w / 2, fh + t), "body"),
        _box((-d / 2, -w / 2, h - t), (d / 2, w / 2, h), "body"),
        _box((-d / 2, -w / 2, fh + t), (d / 2, -w / 2 + t, h - t), "body"),
        _box((-d / 2, -w / 2 + t, fh + t), (-d / 2 + t, split, h - t), "body"),
        _box((-d / 2, split, fh + t), (d / 2, w / 2, h - t), "panel"),
        _box((-d / 2 + t, -w / 2 + t, fh + t), (d / 2 - t, split - t, fh + t + 0.004), "dark"),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (d / 2 - 0.03), sy * (w / 2 - 0.03))
            body.append(
                _box((c[0] - 0.012, c[1] - 0.012, 0.0), (c[0] + 0.012, c[1] + 0.012, fh + 0.001), "dark")
            )
    py = (split + w / 2) / 2
    pw = w / 2 - split
    for i in range(p["num_buttons"]):
        z = h - 0.05 - i * min(0.04, (p["height"] - 0.08) / max(p["num_buttons"], 1))
        body.append(
            _box((d / 2 - 0.001, py - 0.3 * pw, z - 0.01), (d / 2 + 0.004, py + 0.3 * pw, z + 0.01), "dark")
        )
    td, dh, m = p["door_thickness"], h - fh, p["window_margin"]
    door = [
        _box((0.0, GAP, GAP), (td, dw - GAP, dh - GAP), "body"),
        _box((td - 0.001, m, m), (td + 0.001, dw - 2 * m, dh - m), "glass"),
    ]
    hp, grasp = handle(
        p["handle_style"],
        td,
        dw - 0.03,
        dh / 2,
        p["handle_length_ratio"] * dh,
        "z",
        p["handle_standoff"],
        0.014,
    )
    parts = [Part("base", "base", body), Part("door", "door", door + hp, ("handle", grasp, (-1.0, 0.0, 0.0)))]
    # Hinge on the viewer's left (y = -w/2); axis -z swings the free edge toward +x.
    joints = [
        JointSpec(
            "door_hinge",
            "revolute",
            "base",
            "door",
            (d / 2 + GAP, -w / 2, fh),
            (0.0, 0.0, -1.0),
            0.0,
            p["open_limit"],
        )
    ]
    mats = {
        "body": tuple(p["colour"]),
        "panel": tuple(np.clip(np.array(p["colour"]) * 0.7, 0, 1).round(3)),
        "handle": tuple(p["handle_colour"]),
        "glass": (0.05, 0.06, 0.08),
        "dark": (0.1, 0.1, 0.1),
    }
    return Spec(parts, joints, mats)


# ------------------------------------------------------------------------------------------------- trashcan
def sample_trashcan(rng: np.random.Generator) -> dict:
    """Shape parameters of one trashcan instance."""
    return {
        "width": _u(rng, 0.22, 0.38),
        "depth": _u(rng, 0.20, 0.34),
        "height": _u(rng, 0.30, 0.60),
        "wall_thickness": _u(rng, 0.004, 0.010),
        "lid_thickness": _u(rng, 0.010, 0.025),
        "lid_overhang": _u(rng, 0.0, 0.015),
        "tab_width_ratio": _u(rng, 0.2, 0.5),
        "plinth_height": _u(rng, 0.03, 0.06),
        "has_pedal": bool(rng.integers(2)),
        "pedal_length": _u(rng, 0.05, 0.09),
        "open_limit": _u(rng, 1.3, 1.8),
        "colour": _colour(rng, BODY_COLOURS),
        "lid_colour": _colour(rng, BODY_COLOURS),
    }


def build_trashcan(p: dict) -> Spec:
    """Parts and joints of a trashcan from its parameters."""
    w, d, t, pl = p["width"], p["depth"], p["wall_thickness"], p["plinth_height"]
    h = pl + p["height"]
    body = [
        _box((-d / 2 + 0.01, -w / 2 + 0.01, 0.0), (d / 2 - 0.01, w / 2 - 0.01, pl + 0.001), "dark"),
        _box((-d / 2, -w / 2, pl), (d / 2, w / 2, pl + t), "body"),
        _box((-d / 2, -w / 2, pl + t), (-d / 2 + t, w / 2, h), "body"),
        _box((d / 2 - t, -w / 2, pl + t), (d / 2, w / 2, h), "body"),
        _box((-d / 2 + t, -w / 2, pl + t), (d / 2 - t, -w / 2 + t, h), "body"),
        _box((-d / 2 + t, w / 2 - t, pl + t), (d / 2 - t, w / 2, h), "body"),
    ]
    ov, lt = p["lid_overhang"], p["lid_thickness"]
    ld = d + 2 * ov
    tab_w = p["tab_width_ratio"] * w
    tab = _box((ld, -tab_w / 2, -0.012), (ld + 0.018, tab_w / 2, lt), "lid")
    lid = [_box((0.0, -w / 2 - ov, 0.0), (ld, w / 2 + ov, lt), "lid"), tab]
    parts = [Part("base", "base", body), Part("lid", "lid", lid, ("lid_edge", tab, (-1.0, 0.0, 0.0)))]
    joints = [
        JointSpec(
            "lid_hinge",
            "revolute",
            "base",
            "lid",
            (-d / 2 - ov, 0.0, h + GAP),
            (0.0, -1.0, 0.0),
            0.0,
            p["open_limit"],
        )
    ]
    if p["has_pedal"]:
        hz, length = pl * 0.7, p["pedal_length"]
        pedal = _box((0.0, -0.05, -0.006), (length, 0.05, 0.006), "dark")
        parts.append(
            Part(
                "pedal",
                "pedal",
                [pedal],
                ("pedal", _box((length / 2, -0.05, 0.0), (length, 0.05, 0.006), "dark"), (0.0, 0.0, -1.0)),
            )
        )
        limit = round(min(0.3, math.asin(min(1.0, (hz - 0.008) / length))), 4)
        joints.append(
            JointSpec(
                "pedal_hinge",
                "revolute",
                "base",
                "pedal",
                (d / 2 + GAP, 0.0, hz),
                (0.0, 1.0, 0.0),
                0.0,
                limit,
            )
        )
    mats = {"body": tuple(p["colour"]), "lid": tuple(p["lid_colour"]), "dark": (0.12, 0.12, 0.12)}
    return Spec(parts, joints, mats)


GENERATORS = {
    "laptop": (sample_laptop, build_laptop),
    "drawer": (sample_drawer, build_drawer),
    "safe": (sample_safe, build_safe),
    "microwave": (sample_microwave, build_microwave),
    "trashcan": (sample_trashcan, build_trashcan),
}


def rest_bounds(spec: Spec) -> np.ndarray:
    """(2, 3) box of all prims with joints at rest (all joints start at 0, so link frames are translations)."""
    offsets = {spec.parts[0].name: np.zeros(3)}
    for j in spec.joints:
        offsets[j.child] = offsets[j.parent] + np.asarray(j.origin)
    boxes = [bounds(part.prims) + offsets[part.name] for part in spec.parts]
    return np.stack([np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)])


def recentre(spec: Spec) -> Spec:
    """Shift the root part and root joints so the rest box's bottom centre is the origin."""
    lo, hi = rest_bounds(spec)
    shift = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    root = spec.parts[0]
    root.prims = [
        Prim(tuple((np.asarray(q.center) + shift).tolist()), q.size, q.material, q.kind, q.axis)
        for q in root.prims
    ]
    for j in spec.joints:
        if j.parent == root.name:
            j.origin = tuple((np.asarray(j.origin) + shift).tolist())
    return spec


def joint_origin(spec_joint: JointSpec) -> np.ndarray:
    """The joint's URDF origin: a pure translation (procedural link frames are parallel to the object frame)."""
    return make_pose(translation=spec_joint.origin)
