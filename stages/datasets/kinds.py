"""Parametric household object kinds (GSO-30-like) built from SDF primitives.

Every kind draws its proportions, colours and textures from a seeded generator, so one
image leaves real ambiguity: a sofa's depth, a table's hidden legs, a mug's handle side.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from stages.datasets.primitives import Part, rotation

PALETTE = np.array([
    [0.80, 0.20, 0.20], [0.20, 0.45, 0.80], [0.25, 0.65, 0.30], [0.90, 0.75, 0.20],
    [0.55, 0.35, 0.20], [0.85, 0.50, 0.15], [0.50, 0.30, 0.65], [0.15, 0.60, 0.60],
    [0.90, 0.90, 0.85], [0.25, 0.25, 0.28], [0.70, 0.55, 0.40], [0.85, 0.45, 0.60],
])


def _color(rng: np.random.Generator) -> tuple:
    base = PALETTE[rng.integers(len(PALETTE))]
    return tuple(np.clip(base + rng.normal(0, 0.05, 3), 0, 1))


def _stripes(rng: np.random.Generator, p: float = 0.3) -> float:
    return float(rng.uniform(8, 20)) if rng.random() < p else 0.0


def sofa(rng: np.random.Generator) -> list[Part]:
    """A sofa: a seat box and a backrest box, most with an armrest box on each side."""
    L, D, H = rng.uniform(1.2, 2.2), rng.uniform(0.6, 1.0), rng.uniform(0.35, 0.5)
    c, c2 = _color(rng), _color(rng)
    arm_w, back_d, back_h = rng.uniform(0.1, 0.2), rng.uniform(0.12, 0.22), rng.uniform(0.3, 0.55)
    parts = [Part("box", (L / 2, D / 2, H / 2, 0.04), (0, 0, H / 2), color=c, stripes=_stripes(rng)),
             Part("box", (L / 2, back_d / 2, back_h / 2 + H / 2, 0.05), (0, D / 2 - back_d / 2, (H + back_h) / 2), color=c)]
    if rng.random() < 0.85:
        for s in (-1, 1):
            parts.append(Part("box", (arm_w / 2, D / 2, H * 0.65, 0.04), (s * (L / 2 - arm_w / 2), 0, H * 0.65), color=c2))
    return parts


def chair(rng: np.random.Generator) -> list[Part]:
    """A chair: a thin seat slab, a backrest panel and four square legs."""
    W, D, H = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.5)
    c, c2 = _color(rng), _color(rng)
    leg = rng.uniform(0.025, 0.045)
    parts = [Part("box", (W / 2, D / 2, 0.03, 0.01), (0, 0, H), color=c),
             Part("box", (W / 2, 0.025, rng.uniform(0.2, 0.35), 0.01), (0, D / 2 - 0.025, H + 0.25), color=c)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(Part("box", (leg, leg, H / 2, 0.0), (sx * (W / 2 - leg), sy * (D / 2 - leg), H / 2), color=c2))
    return parts


def table(rng: np.random.Generator) -> list[Part]:
    """A table: a rectangular top on four square legs or, three in ten, a round top on a pedestal and a disc foot."""
    W, D, H = rng.uniform(0.8, 1.6), rng.uniform(0.5, 1.0), rng.uniform(0.5, 0.8)
    c, c2 = _color(rng), _color(rng)
    parts = []
    if rng.random() < 0.3:
        R = rng.uniform(0.4, 0.6)
        parts.append(Part("cylinder", (R, 0.03), (0, 0, H), color=c, stripes=_stripes(rng)))
        parts.append(Part("cylinder", (0.05, H / 2), (0, 0, H / 2), color=c2))
        parts.append(Part("cylinder", (R * 0.5, 0.03), (0, 0, 0.03), color=c2))
        return parts
    parts.append(Part("box", (W / 2, D / 2, 0.035, 0.01), (0, 0, H), color=c, stripes=_stripes(rng)))
    leg = rng.uniform(0.03, 0.06)
    inset = rng.uniform(0.0, 0.1)
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(Part("box", (leg, leg, H / 2, 0.0), (sx * (W / 2 - leg - inset), sy * (D / 2 - leg - inset), H / 2), color=c2))
    return parts


def mug(rng: np.random.Generator) -> list[Part]:
    """A mug: a cylinder hollowed from the top with a torus handle on a random side (a view may hide it)."""
    R, H = rng.uniform(0.25, 0.4), rng.uniform(0.5, 0.9)
    c = _color(rng)
    ang = rng.uniform(0, 360)
    hx, hy = np.cos(np.deg2rad(ang)) * R, np.sin(np.deg2rad(ang)) * R
    return [Part("cylinder", (R, H / 2), (0, 0, H / 2), color=c, stripes=_stripes(rng, 0.5)),
            Part("cylinder", (R - 0.04, H / 2), (0, 0, H / 2 + 0.05), carve=True),
            Part("torus", (H * 0.25, 0.035), (hx * 1.05, hy * 1.05, H / 2), rotation(x=90, z=ang), color=c)]


def bottle(rng: np.random.Generator) -> list[Part]:
    """A bottle: a cylindrical body, a conical shoulder, a narrow cylindrical neck and a wider cap."""
    R, H = rng.uniform(0.15, 0.3), rng.uniform(0.8, 1.4)
    neck = rng.uniform(0.05, 0.1)
    c, c2 = _color(rng), _color(rng)
    return [Part("cylinder", (R, H * 0.3), (0, 0, H * 0.3), color=c, stripes=_stripes(rng, 0.4)),
            Part("cone", (R, neck, H * 0.12), (0, 0, H * 0.72), color=c),
            Part("cylinder", (neck, H * 0.1), (0, 0, H * 0.92), color=c),
            Part("cylinder", (neck * 1.2, H * 0.04), (0, 0, H * 1.04), color=c2)]


def teapot(rng: np.random.Generator) -> list[Part]:
    """A teapot: an ellipsoid body, a slanted cylinder spout, a torus handle opposite, a flat lid and a knob."""
    a, c_ = rng.uniform(0.35, 0.5), rng.uniform(0.25, 0.4)
    col, col2 = _color(rng), _color(rng)
    ang = rng.uniform(-20, 20)
    return [Part("ellipsoid", (a, a * rng.uniform(0.8, 1.0), c_), (0, 0, c_), color=col, stripes=_stripes(rng)),
            Part("cylinder", (0.045, 0.2), (a * 1.05, 0, c_ * 1.1), rotation(y=50, z=ang), color=col),
            Part("torus", (c_ * 0.55, 0.04), (-a * 0.95, 0, c_ * 1.1), rotation(x=90), color=col),
            Part("cylinder", (a * 0.35, 0.04), (0, 0, 2 * c_ - 0.01), color=col2),
            Part("ellipsoid", (0.06, 0.06, 0.05), (0, 0, 2 * c_ + 0.05), color=col2)]


def _vehicle(rng, cars: int):
    L, W, H = rng.uniform(0.9, 1.4), rng.uniform(0.35, 0.5), rng.uniform(0.35, 0.55)
    col = _color(rng)
    parts = []
    gap = 0.08
    total = cars * L + (cars - 1) * gap
    wheel = H * rng.uniform(0.18, 0.26)
    for k in range(cars):
        x0 = -total / 2 + L / 2 + k * (L + gap)
        parts.append(Part("box", (L / 2, W / 2, H / 2, 0.06), (x0, 0, wheel + H / 2), color=col if k == 0 else _color(rng)))
        parts.append(Part("box", (L / 2 * 0.9, W / 2 + 0.005, H * 0.12, 0.0), (x0, 0, wheel + H * 0.72), color=(0.2, 0.25, 0.35)))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(Part("cylinder", (wheel, 0.04), (x0 + sx * L * 0.32, sy * W / 2, wheel), rotation(x=90), color=(0.1, 0.1, 0.1)))
    return parts


def bus(rng: np.random.Generator) -> list[Part]:
    """A bus: one car of :func:`_vehicle` (a rounded box body with a window band, on four cylinder wheels)."""
    return _vehicle(rng, 1)


def train(rng: np.random.Generator) -> list[Part]:
    """A train: two or three :func:`_vehicle` cars in a row, the later ones in colours of their own."""
    return _vehicle(rng, int(rng.integers(2, 4)))


def toaster(rng: np.random.Generator) -> list[Part]:
    """A toaster: a rounded box with one or two slots carved into its top and a small lever box on one side."""
    W, D, H = rng.uniform(0.5, 0.8), rng.uniform(0.3, 0.45), rng.uniform(0.35, 0.5)
    col = _color(rng)
    parts = [Part("box", (W / 2, D / 2, H / 2, 0.06), (0, 0, H / 2), color=col, stripes=_stripes(rng))]
    slots = int(rng.integers(1, 3))
    for k in range(slots):
        y = (k - (slots - 1) / 2) * D * 0.4
        parts.append(Part("box", (W * 0.35, 0.03, H * 0.3), (0, y, H), carve=True))
    parts.append(Part("box", (0.03, 0.04, 0.03), (W / 2 + 0.02, 0, H * 0.7), color=(0.15, 0.15, 0.15)))
    return parts


def alarm_clock(rng: np.random.Generator) -> list[Part]:
    """An alarm clock: a cylinder lying face forward with a pale dial disc, two ellipsoid bells on top and two feet."""
    R, T = rng.uniform(0.3, 0.45), rng.uniform(0.12, 0.25)
    col, col2 = _color(rng), _color(rng)
    base = R + 0.06
    parts = [Part("cylinder", (R, T / 2), (0, 0, base), rotation(x=90), color=col),
             Part("cylinder", (R * 0.85, 0.01), (0, -T / 2, base), rotation(x=90), color=(0.95, 0.95, 0.9))]
    for s in (-1, 1):
        parts.append(Part("ellipsoid", (R * 0.3, R * 0.3, R * 0.22), (s * R * 0.6, 0, base + R * 0.85), color=col2))
        parts.append(Part("cylinder", (0.025, 0.05), (s * R * 0.6, 0, 0.04), color=col2))
    return parts


def backpack(rng: np.random.Generator) -> list[Part]:
    """A backpack: a rounded box, a pocket box on the front, two strap boxes on the back and a torus handle on top."""
    W, D, H = rng.uniform(0.5, 0.7), rng.uniform(0.25, 0.4), rng.uniform(0.7, 1.0)
    col, col2 = _color(rng), _color(rng)
    parts = [Part("box", (W / 2, D / 2, H / 2, 0.12), (0, 0, H / 2), color=col, stripes=_stripes(rng)),
             Part("box", (W * 0.38, D * 0.25, H * 0.22, 0.06), (0, -D / 2 - D * 0.12, H * 0.3), color=col2)]
    for s in (-1, 1):
        parts.append(Part("box", (0.04, 0.03, H * 0.38, 0.01), (s * W * 0.25, D / 2 + 0.03, H * 0.5), color=col2))
    parts.append(Part("torus", (0.08, 0.02), (0, 0, H + 0.03), rotation(x=90), color=col2))
    return parts


def blocks(rng: np.random.Generator) -> list[Part]:
    """Toy blocks: a stack of three to six boxes and cylinders, each shifted and turned at random about the vertical."""
    parts, z = [], 0.0
    for _ in range(int(rng.integers(3, 7))):
        kind = rng.choice(["box", "cylinder", "box"])
        col = _color(rng)
        if kind == "box":
            h = rng.uniform(0.08, 0.2)
            size = (rng.uniform(0.1, 0.35), rng.uniform(0.1, 0.35), h, 0.01)
        else:
            h = rng.uniform(0.08, 0.2)
            size = (rng.uniform(0.08, 0.25), h)
        parts.append(Part(kind, size, (rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), z + h),
                          rotation(z=rng.uniform(0, 90)), color=col))
        z += 2 * h
    return parts


def shelf(rng: np.random.Generator) -> list[Part]:
    """A shelf: two side panels, a back panel and two to five boards spaced evenly from bottom to top."""
    W, D, H = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.45), rng.uniform(0.8, 1.6)
    col = _color(rng)
    t = 0.025
    parts = [Part("box", (t, D / 2, H / 2), (s * (W / 2 - t), 0, H / 2), color=col) for s in (-1, 1)]
    parts.append(Part("box", (W / 2, t / 2, H / 2), (0, D / 2 - t / 2, H / 2), color=col))
    n = int(rng.integers(2, 6))
    for k in range(n):
        parts.append(Part("box", (W / 2, D / 2, t), (0, 0, t + k * (H - 2 * t) / (n - 1)), color=col))
    return parts


def lamp(rng: np.random.Generator) -> list[Part]:
    """A lamp: a disc base, a thin cylinder pole and a conical shade hollowed by a slightly smaller cone."""
    H, Rb = rng.uniform(0.8, 1.3), rng.uniform(0.15, 0.25)
    col, col2 = _color(rng), _color(rng)
    rs_b, rs_t, hs = rng.uniform(0.2, 0.35), rng.uniform(0.1, 0.2), rng.uniform(0.12, 0.2)
    return [Part("cylinder", (Rb, 0.03), (0, 0, 0.03), color=col2),
            Part("cylinder", (0.02, H / 2), (0, 0, H / 2), color=col2),
            Part("cone", (rs_b, rs_t, hs), (0, 0, H), color=col, stripes=_stripes(rng)),
            Part("cone", (rs_b - 0.02, rs_t - 0.02, hs + 0.01), (0, 0, H), carve=True)]


def bowl(rng: np.random.Generator) -> list[Part]:
    """A bowl: an ellipsoid hollowed by a smaller one and cut off flat by a box at or above its middle."""
    R = rng.uniform(0.4, 0.6)
    flat = rng.uniform(0.5, 0.9)
    col = _color(rng)
    return [Part("ellipsoid", (R, R, R * flat), (0, 0, R * flat), color=col, stripes=_stripes(rng, 0.5)),
            Part("ellipsoid", (R - 0.04, R - 0.04, R * flat - 0.04), (0, 0, R * flat), carve=True),
            Part("box", (R * 1.2, R * 1.2, R), (0, 0, R * flat + R * rng.uniform(0.0, 0.3) + R), carve=True)]


def shoe(rng: np.random.Generator) -> list[Part]:
    """A shoe: a flat sole, a long ellipsoid upper and a taller ellipsoid at the heel, cut flat at the ground."""
    L, W = rng.uniform(0.9, 1.2), rng.uniform(0.3, 0.42)
    col, col2 = _color(rng), _color(rng)
    return [Part("box", (L / 2, W / 2, 0.04, 0.03), (0, 0, 0.04), color=col2),
            Part("ellipsoid", (L * 0.48, W * 0.48, rng.uniform(0.15, 0.25)), (0.02, 0, 0.08), color=col, stripes=_stripes(rng)),
            Part("ellipsoid", (L * 0.2, W * 0.45, rng.uniform(0.25, 0.4)), (-L * 0.28, 0, 0.2), color=col),
            Part("box", (L, W, 0.2), (0, 0, -0.2), carve=True)]


def stool(rng: np.random.Generator) -> list[Part]:
    """A stool: a round seat disc on three or four thin cylinder legs."""
    R, H = rng.uniform(0.2, 0.35), rng.uniform(0.5, 0.8)
    col, col2 = _color(rng), _color(rng)
    legs = int(rng.integers(3, 5))
    parts = [Part("cylinder", (R, 0.03), (0, 0, H), color=col)]
    for k in range(legs):
        a = 2 * np.pi * k / legs
        parts.append(Part("cylinder", (0.025, H / 2), (np.cos(a) * R * 0.7, np.sin(a) * R * 0.7, H / 2), color=col2))
    return parts


def cups(rng: np.random.Generator) -> list[Part]:
    """Stacking cups: two to four solid cones widening upwards, stacked, each narrower than the one below."""
    parts, z = [], 0.0
    R0 = rng.uniform(0.2, 0.3)
    for k in range(int(rng.integers(2, 5))):
        R = R0 * (1 - 0.1 * k)
        h = rng.uniform(0.15, 0.25)
        col = _color(rng)
        parts.append(Part("cone", (R * 0.8, R, h), (0, 0, z + h), color=col))
        z += h * 1.2
    return parts


KINDS: dict[str, Callable[[np.random.Generator], list[Part]]] = {
    "sofa": sofa, "chair": chair, "table": table, "mug": mug, "bottle": bottle, "teapot": teapot,
    "bus": bus, "train": train, "toaster": toaster, "alarm_clock": alarm_clock, "backpack": backpack,
    "blocks": blocks, "shelf": shelf, "lamp": lamp, "bowl": bowl, "shoe": shoe, "stool": stool, "cups": cups,
}
