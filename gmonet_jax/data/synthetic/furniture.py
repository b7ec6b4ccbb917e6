"""Furniture and clutter of the synthetic rooms, each a list of mesh parts (:mod:`.mesh` primitives) in a local
frame: x across, y front-to-back (the back of wall-standing pieces at local -y), z up from the floor at 0.

Every function draws its random sizes from ``rng`` in a fixed order (the dataset's byte-identity depends on it).
"""

from __future__ import annotations

import numpy as np

from gmonet_jax.data.synthetic.mesh import box, cylinder, sphere, yaw_matrix


def surface_clutter(rng, x0, x1, y0, y1, z, count):
    """Small objects resting on a horizontal surface [x0, x1] x [y0, y1] at height z (local frame)."""
    parts = []
    for _ in range(count):
        kind = rng.choice(["book", "cup", "bottle", "ball", "carton"], p=[0.3, 0.2, 0.2, 0.1, 0.2])
        cx, cy = rng.uniform(x0 + 0.08, x1 - 0.08), rng.uniform(y0 + 0.08, y1 - 0.08)
        if kind == "book":
            w, d, h = rng.uniform(0.15, 0.3), rng.uniform(0.12, 0.22), rng.uniform(0.02, 0.25)
            parts.append(box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + h)))
        elif kind == "carton":
            w, d, h = rng.uniform(0.1, 0.35), rng.uniform(0.1, 0.3), rng.uniform(0.08, 0.3)
            parts.append(box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + h)))
        elif kind == "cup":
            parts.append(cylinder((cx, cy), z, rng.uniform(0.03, 0.05), rng.uniform(0.08, 0.12), 10))
        elif kind == "bottle":
            r, h = rng.uniform(0.03, 0.05), rng.uniform(0.2, 0.32)
            parts.append(cylinder((cx, cy), z, r, h, 10))
            parts.append(cylinder((cx, cy), z + h, r * 0.4, 0.06, 8))
        else:
            r = rng.uniform(0.05, 0.12)
            parts.append(sphere((cx, cy, z + r), r, 6, 10))
    return parts


def table(rng, w, d, h, clutter=True):
    """A w x d table of height h on four legs, with clutter on its top unless ``clutter`` is False."""
    top = 0.035
    leg = 0.05
    parts = [box((-w / 2, -d / 2, h - top), (w / 2, d / 2, h))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - leg), sy * (d / 2 - leg)
            parts.append(box((x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, h - top)))
    if clutter:
        parts += surface_clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(2, 9)))
    return parts


def chair(rng, s=0.45):
    """An s x s chair: seat at 0.45 m, four legs, back rest at local -y."""
    h = 0.45
    leg = 0.035
    parts = [box((-s / 2, -s / 2, h - 0.04), (s / 2, s / 2, h)),
             box((-s / 2, -s / 2 - 0.04, h), (s / 2, -s / 2, h + 0.45))]  # back rest at local -y
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (s / 2 - leg), sy * (s / 2 - leg)
            parts.append(box((x - leg / 2, y - leg / 2, 0.0), (x + leg / 2, y + leg / 2, h - 0.04)))
    return parts


def shelf(rng, w, d, h, boards, clutter=True):
    """An open w x d x h shelving unit with ``boards`` boards (back at local -y), clutter on all but the top
    board unless ``clutter`` is False."""
    t = 0.025
    parts = [box((-w / 2, -d / 2, 0.0), (-w / 2 + t, d / 2, h)), box((w / 2 - t, -d / 2, 0.0), (w / 2, d / 2, h)),
             box((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + t, h))]  # sides and back (back at local -y)
    levels = np.linspace(0.05, h - t, boards)
    for z in levels:
        parts.append(box((-w / 2 + t, -d / 2 + t, z), (w / 2 - t, d / 2, z + t)))
    if clutter:
        for z in levels[:-1]:
            parts += surface_clutter(rng, -w / 2 + t, w / 2 - t, -d / 2 + t, d / 2, z + t, int(rng.integers(1, 7)))
    return parts


def cabinet(rng, w, d, h):
    """A closed w x d x h cabinet with 1-3 door fronts at local +y, and clutter on top half of the time."""
    parts = [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))]
    # doors / drawer fronts: thin slabs proud of the front face
    n = int(rng.integers(1, 4))
    edges = np.linspace(-w / 2 + 0.02, w / 2 - 0.02, n + 1)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        parts.append(box((a + 0.01, d / 2, 0.08), (b - 0.01, d / 2 + 0.02, h - 0.04)))
    if rng.random() < 0.5:
        parts += surface_clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(1, 6)))
    return parts


def sofa(rng, w, d):
    """A w x d sofa: seat block, back rest at local -y, two arm rests."""
    return [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, 0.42)),
            box((-w / 2, -d / 2, 0.42), (w / 2, -d / 2 + 0.2, 0.85)),
            box((-w / 2, -d / 2, 0.42), (-w / 2 + 0.18, d / 2, 0.62)),
            box((w / 2 - 0.18, -d / 2, 0.42), (w / 2, d / 2, 0.62))]


def kitchen_unit(rng):
    """A base cabinet with its worktop, clutter on the worktop and (mostly) a wall cabinet above (0.6 x 0.6 m)."""
    parts = cabinet(rng, 0.6, 0.6, 0.9)[:2]  # carcass + one door, no random top clutter
    parts.append(box((-0.3, -0.3, 0.9), (0.3, 0.32, 0.93)))  # worktop
    parts += surface_clutter(rng, -0.3, 0.3, -0.3, 0.3, 0.93, int(rng.integers(0, 4)))
    if rng.random() < 0.8:  # wall cabinet fixed to the wall above the counter
        parts.append(box((-0.3, -0.3, 1.45), (0.3, 0.05, 2.15)))
        parts.append(box((-0.28, 0.05, 1.47), (0.28, 0.07, 2.13)))
    return parts


def floor_lamp(h):
    """Base disc, pole of height ``h`` and shade."""
    return [cylinder((0.0, 0.0), 0.0, 0.15, 0.03), cylinder((0.0, 0.0), 0.03, 0.015, h),
            cylinder((0.0, 0.0), h, 0.18, 0.25)]


def box_pile(rng, base):
    """A stack of 2-4 boxes, each resting on the one below, turned a little (bottom box ``base`` wide)."""
    parts, z, size = [], 0.0, base
    for _ in range(int(rng.integers(2, 5))):
        h, a = rng.uniform(0.15, 0.4), rng.uniform(-0.4, 0.4)
        v, f = box((-size / 2, -size * 0.4, z), (size / 2, size * 0.4, z + h))
        parts.append((v @ yaw_matrix(a).T, f))
        z, size = z + h, size * rng.uniform(0.6, 0.9)
    return parts


def standing_panel(w, h):
    """A thin w x h panel (screen, whiteboard) on two feet, its bottom 0.1 m above the floor."""
    return [box((-w / 2, -0.015, 0.1), (w / 2, 0.015, 0.1 + h)),
            box((-w / 2, -0.2, 0.0), (-w / 2 + 0.05, 0.2, 0.1)),
            box((w / 2 - 0.05, -0.2, 0.0), (w / 2, 0.2, 0.1))]
