"""Furniture and clutter of the synthetic rooms, each a list of mesh parts (:mod:`.mesh` primitives) in a local
frame: x across, y front-to-back (the back of wall-standing pieces at local -y), z up from the floor at 0.

Every function draws its random sizes from ``rng`` in a fixed order (the dataset's byte-identity depends on it).
"""

from __future__ import annotations

import numpy as np

from gmonet_jax.data.synthetic.mesh import (
    axis_matrix,
    box,
    cylinder,
    ellipsoid,
    frustum,
    sphere,
    transform_part,
    yaw_matrix,
)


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


# --- the furniture of the "varied" rooms (SyntheticConfig.scene_style): more kinds, randomised shapes ---------


def _turned(parts, yaw, offset=(0.0, 0.0, 0.0)):
    """``parts`` turned by ``yaw`` about z and moved by ``offset`` (a sub-assembly placed inside a piece)."""
    return [transform_part(p, yaw_matrix(yaw), offset) for p in parts]


def _spot(rng, a, b, margin=0.1):
    """A random coordinate in [a + margin, b - margin] (the middle when the range is narrower)."""
    return rng.uniform(a + margin, b - margin) if b - a > 2 * margin else (a + b) / 2


def varied_clutter(rng, x0, x1, y0, y1, z, count):
    """:func:`surface_clutter` plus turned boxes, plants in pots, lamps, bowls and laptops (open lids), so that
    surfaces are less alike."""
    parts = []
    for _ in range(count):
        kind = rng.choice(["classic", "turned", "pot", "lamp", "bowl", "laptop"], p=[0.45, 0.2, 0.1, 0.08, 0.1, 0.07])
        cx, cy = _spot(rng, x0, x1), _spot(rng, y0, y1)
        if kind == "classic":
            parts += surface_clutter(rng, cx - 0.09, cx + 0.09, cy - 0.09, cy + 0.09, z, 1)
        elif kind == "turned":
            w, d, h = rng.uniform(0.06, 0.3), rng.uniform(0.06, 0.25), rng.uniform(0.03, 0.25)
            parts += _turned([box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))], rng.uniform(0, np.pi), (cx, cy, z))
        elif kind == "pot":
            parts += plant(rng, small=True, at=(cx, cy, z))
        elif kind == "lamp":
            h = rng.uniform(0.25, 0.5)
            parts += [cylinder((cx, cy), z, 0.07, 0.02, 10), cylinder((cx, cy), z, 0.01, h, 6),
                      frustum((cx, cy), z + h - 0.05, rng.uniform(0.08, 0.13), rng.uniform(0.04, 0.08), 0.14, 10)]
        elif kind == "bowl":
            parts.append(frustum((cx, cy), z, rng.uniform(0.04, 0.07), rng.uniform(0.08, 0.14),
                                 rng.uniform(0.05, 0.1), 12))
        else:
            parts += laptop(rng, cx, cy, z)
    return parts


def laptop(rng, cx, cy, z):
    """A laptop at (cx, cy) on a surface at height z: base slab and a lid opened 95-125 degrees."""
    w, d = rng.uniform(0.3, 0.38), rng.uniform(0.21, 0.26)
    lid = transform_part(box((-w / 2, 0.0, 0.0), (w / 2, 0.008, d)), axis_matrix(0, -rng.uniform(0.0, 0.5)))
    return [box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + 0.018)),
            transform_part(lid, yaw_matrix(0.0), (cx, cy - d / 2, z + 0.018))]


def monitor(rng, cx, cy, z):
    """A flat screen on a stand on a desk top at height z, the screen facing local +y."""
    w, h, t = rng.uniform(0.45, 0.75), rng.uniform(0.28, 0.45), rng.uniform(0.015, 0.05)
    lift = rng.uniform(0.06, 0.16)
    return [box((cx - 0.12, cy - 0.1, z), (cx + 0.12, cy + 0.08, z + 0.015)),
            box((cx - 0.025, cy - 0.04, z), (cx + 0.025, cy - 0.01, z + lift + 0.1)),
            box((cx - w / 2, cy - 0.01, z + lift), (cx + w / 2, cy - 0.01 + t, z + lift + h))]


def desk(rng, w, d, h):
    """A w x d desk of height h in one of three builds (legs, side panels, a drawer pedestal), with 0-2 monitors
    and a keyboard at the back (local -y) or a laptop, and clutter."""
    top = rng.uniform(0.025, 0.045)
    parts = [box((-w / 2, -d / 2, h - top), (w / 2, d / 2, h))]
    build = rng.integers(3)
    if build == 0:
        parts += table(rng, w, d, h, clutter=False)[1:]
    else:  # two side panels (or a panel and a drawer pedestal) and a modesty panel at the back
        parts.append(box((-w / 2, -d / 2 + 0.02, 0.0), (-w / 2 + 0.025, d / 2 - 0.02, h - top)))
        if build == 1:
            parts.append(box((w / 2 - 0.025, -d / 2 + 0.02, 0.0), (w / 2, d / 2 - 0.02, h - top)))
        else:
            pw = rng.uniform(0.35, 0.45)
            parts.append(box((w / 2 - pw, -d / 2 + 0.03, 0.0), (w / 2 - 0.01, d / 2 - 0.03, h - top)))
            dz = (h - top - 0.1) / 3
            for z in 0.05 + dz * np.arange(3):
                parts.append(box((w / 2 - pw + 0.02, d / 2 - 0.03, z + 0.01),
                                 (w / 2 - 0.03, d / 2 - 0.01, z + dz - 0.01)))
        parts.append(box((-w / 2 + 0.03, -d / 2 + 0.02, h * 0.35), (w / 2 - 0.03, -d / 2 + 0.04, h - top)))
    screens = int(rng.choice([0, 1, 1, 2]))
    for k in range(screens):
        parts += monitor(rng, (k - (screens - 1) / 2) * 0.6 * min(1.0, w / 1.2), -d / 2 + 0.15, h)
    if screens:
        parts.append(box((-0.22, -0.02, h), (0.22, 0.13, h + 0.025)))  # keyboard
    elif rng.random() < 0.6:
        parts += laptop(rng, rng.uniform(-w / 4, w / 4), 0.0, h)
    parts += varied_clutter(rng, -w / 2, w / 2, -d / 2 + 0.05, d / 2, h, int(rng.integers(1, 6)))
    return parts


def l_desk(rng, w, depth, d):
    """An L-shaped corner desk: a w x d top along local -y and a return wing on the left or right reaching to
    ``depth``; side panels, a monitor, clutter. Footprint w x depth."""
    h, side = rng.uniform(0.72, 0.76), rng.choice([-1.0, 1.0])
    y0 = -depth / 2
    wing = (side * (w / 2 - d), side * w / 2)
    wx0, wx1 = min(wing), max(wing)
    parts = [box((-w / 2, y0, h - 0.03), (w / 2, y0 + d, h)), box((wx0, y0 + d, h - 0.03), (wx1, depth / 2, h))]
    parts += [box((-w / 2, y0, 0.0), (-w / 2 + 0.025, y0 + d, h - 0.03)) if side > 0 else
              box((w / 2 - 0.025, y0, 0.0), (w / 2, y0 + d, h - 0.03)),
              box((wx0, depth / 2 - 0.025, 0.0), (wx1, depth / 2, h - 0.03)),
              box((wx0 + 0.02, y0 + 0.01, 0.0), (wx1 - 0.02, y0 + d - 0.01, 0.25))]
    parts += monitor(rng, -side * w / 6, y0 + 0.15, h)
    parts += varied_clutter(rng, wx0, wx1, y0 + d, depth / 2, h, int(rng.integers(1, 5)))
    return parts


def round_table(rng, r, h, clutter=True):
    """A round table of radius r and height h: a pedestal on a disc foot or on a cross of feet, or four legs."""
    parts = [cylinder((0.0, 0.0), h - 0.03, r, 0.03, 24)]
    build = rng.integers(3)
    if build == 0:
        parts += [cylinder((0.0, 0.0), 0.0, rng.uniform(0.25, 0.4) * r + 0.1, 0.03, 16),
                  cylinder((0.0, 0.0), 0.0, rng.uniform(0.04, 0.07), h - 0.03, 10)]
    elif build == 1:
        foot = 0.7 * r
        parts += [box((-foot, -0.03, 0.0), (foot, 0.03, 0.05)), box((-0.03, -foot, 0.0), (0.03, foot, 0.05)),
                  cylinder((0.0, 0.0), 0.0, 0.05, h - 0.03, 10)]
    else:
        for a in np.pi / 4 + np.arange(4) * np.pi / 2:
            x, y = 0.65 * r * np.cos(a), 0.65 * r * np.sin(a)
            parts.append(cylinder((x, y), 0.0, 0.025, h - 0.03, 8))
    if clutter:
        s = r / np.sqrt(2)
        parts += varied_clutter(rng, -s, s, -s, s, h, int(rng.integers(1, 6)))
    return parts


def stool(rng):
    """A round stool (seat 0.45-0.8 m high) on three or four legs or on a pedestal with a foot disc."""
    r, h = rng.uniform(0.15, 0.22), rng.uniform(0.45, 0.8)
    parts = [cylinder((0.0, 0.0), h - 0.05, r, 0.05, 14)]
    if rng.random() < 0.5:
        n = int(rng.integers(3, 5))
        for a in np.arange(n) * 2 * np.pi / n + rng.uniform(0, np.pi):
            parts.append(cylinder((0.75 * r * np.cos(a), 0.75 * r * np.sin(a)), 0.0, 0.015, h - 0.05, 6))
    else:
        parts += [cylinder((0.0, 0.0), 0.0, r * 1.1, 0.025, 14), cylinder((0.0, 0.0), 0.0, 0.025, h - 0.05, 8)]
    return parts


def office_chair(rng):
    """A swivel chair: five-star base with castors, a column, a seat and a reclined back rest at local -y."""
    seat, h = rng.uniform(0.44, 0.52), rng.uniform(0.42, 0.52)
    parts = []
    for a in np.arange(5) * 2 * np.pi / 5 + rng.uniform(0, 2 * np.pi):
        parts += _turned([box((0.0, -0.02, 0.05), (0.3, 0.02, 0.09))], a)
        parts.append(sphere((0.28 * np.cos(a), 0.28 * np.sin(a), 0.03), 0.03, 4, 6))
    parts.append(cylinder((0.0, 0.0), 0.09, 0.03, h - 0.15, 8))
    parts.append(box((-seat / 2, -seat / 2, h - 0.07), (seat / 2, seat / 2, h)))
    back = box((-seat / 2 + 0.02, 0.0, 0.0), (seat / 2 - 0.02, 0.05, rng.uniform(0.4, 0.65)))
    parts.append(transform_part(back, axis_matrix(0, rng.uniform(-0.3, -0.05)), (0.0, -seat / 2 - 0.02, h + 0.05)))
    if rng.random() < 0.6:
        for sx in (-1, 1):
            parts.append(box((sx * seat / 2 - 0.03, -0.15, h + 0.18), (sx * seat / 2 + 0.03, 0.15, h + 0.22)))
            parts.append(box((sx * seat / 2 - 0.015, -0.05, h), (sx * seat / 2 + 0.015, 0.0, h + 0.18)))
    return parts


def cushioned_sofa(rng, w, d, ret=0.0):
    """A w x d sofa with one back cushion per seat, arm rests of random size and (``ret`` > 0: an L-shaped
    sofa) a return of ``ret`` m on one side; raised on feet half of the time. Footprint w x (d + ret)."""
    arm, seat_h = rng.uniform(0.1, 0.28), rng.uniform(0.38, 0.46)
    back_h, lift = rng.uniform(0.75, 0.95), (rng.uniform(0.08, 0.15) if rng.random() < 0.5 else 0.0)
    y0 = -(d + ret) / 2
    side = rng.choice([-1.0, 1.0])
    parts = [box((-w / 2, y0, lift), (w / 2, y0 + d, seat_h)),
             box((-w / 2, y0, lift), (w / 2, y0 + 0.22, back_h))]
    if ret > 0:
        x0, x1 = (w / 2 - d, w / 2) if side > 0 else (-w / 2, -w / 2 + d)
        parts.append(box((x0, y0 + d, lift), (x1, y0 + d + ret, seat_h)))
        parts.append(box((-w / 2, y0, lift), (-w / 2 + arm, y0 + d, seat_h + 0.2)) if side > 0 else
                     box((w / 2 - arm, y0, lift), (w / 2, y0 + d, seat_h + 0.2)))
    else:
        parts += [box((-w / 2, y0, lift), (-w / 2 + arm, y0 + d, seat_h + 0.2)),
                  box((w / 2 - arm, y0, lift), (w / 2, y0 + d, seat_h + 0.2))]
    seats = max(1, int(round((w - 2 * arm) / rng.uniform(0.55, 0.75))))
    edges = np.linspace(-w / 2 + arm, w / 2 - arm, seats + 1)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        parts.append(box((a + 0.02, y0 + 0.22, seat_h), (b - 0.02, y0 + 0.4, back_h - 0.05)))
        parts.append(box((a + 0.02, y0 + 0.22, seat_h), (b - 0.02, y0 + d - 0.02, seat_h + 0.1)))
    if lift:
        for x in (-w / 2 + 0.05, w / 2 - 0.05):
            for y in (y0 + 0.05, y0 + d - 0.05):
                parts.append(cylinder((x, y), 0.0, 0.025, lift, 6))
    for _ in range(int(rng.integers(0, 3))):  # throw pillows
        x = _spot(rng, -w / 2 + arm, w / 2 - arm, 0.15)
        parts.append(ellipsoid((x, y0 + 0.45, seat_h + 0.2), (0.18, 0.07, 0.17)))
    return parts


def bed(rng, w, length):
    """A w x length bed, its headboard at local -y: frame, mattress, blanket, pillows, maybe a footboard."""
    frame_h, mat = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.25)
    y0, y1 = -length / 2, length / 2
    parts = [box((-w / 2, y0, 0.0), (w / 2, y1, frame_h)),
             box((-w / 2 + 0.03, y0 + 0.05, frame_h), (w / 2 - 0.03, y1 - 0.03, frame_h + mat)),
             box((-w / 2, y0, 0.0), (w / 2, y0 + 0.06, frame_h + mat + rng.uniform(0.3, 0.7)))]
    top = frame_h + mat
    fold = rng.uniform(0.3, 0.5) * length
    parts.append(box((-w / 2 - 0.02, y0 + fold, top - 0.2), (w / 2 + 0.02, y1 - 0.01, top + 0.04)))
    n = 1 if w < 1.2 else 2
    for k in range(n):
        x = (k - (n - 1) / 2) * w / 2
        parts.append(ellipsoid((x, y0 + 0.3, top + 0.06), (min(0.32, w / 2 - 0.1), 0.18, 0.08)))
    if rng.random() < 0.4:
        parts.append(box((-w / 2, y1 - 0.05, 0.0), (w / 2, y1, top + 0.15)))
    return parts


def plant(rng, small=False, at=(0.0, 0.0, 0.0)):
    """A potted plant standing at ``at``: a pot (tapered cylinder), and a bush of 4-12 spheres / ellipsoids,
    a tree (stem and a crown of spheres) or a tuft of tilted thin leaves."""
    x, y, z = at
    s = 0.35 if small else 1.0
    r0 = rng.uniform(0.1, 0.2) * s
    ph = rng.uniform(0.2, 0.45) * s
    parts = [frustum((x, y), z, r0, r0 * rng.uniform(1.1, 1.4), ph, 12)]
    kind = rng.integers(3)
    if kind == 0:
        for _ in range(int(rng.integers(4, 13))):
            rr = rng.uniform(0.07, 0.2) * s
            c = (x + rng.normal(0, 0.1 * s), y + rng.normal(0, 0.1 * s), z + ph + rng.uniform(0.05, 0.45) * s)
            parts.append(ellipsoid(c, (rr, rr * rng.uniform(0.7, 1.3), rr * rng.uniform(0.6, 1.1)), 5, 8))
    elif kind == 1:
        stem = rng.uniform(0.5, 1.3) * s
        parts.append(cylinder((x, y), z + ph, 0.02 * s + 0.005, stem, 6))
        for _ in range(int(rng.integers(3, 8))):
            rr = rng.uniform(0.1, 0.25) * s
            parts.append(sphere((x + rng.normal(0, 0.12 * s), y + rng.normal(0, 0.12 * s),
                                 z + ph + stem + rng.normal(0, 0.1 * s)), rr, 5, 8))
    else:
        for _ in range(int(rng.integers(5, 12))):
            ln = rng.uniform(0.3, 0.9) * s
            leaf = box((-0.025 * s - 0.005, -0.004, 0.0), (0.025 * s + 0.005, 0.004, ln))
            rot = yaw_matrix(rng.uniform(0, 2 * np.pi)) @ axis_matrix(0, rng.uniform(0.1, 0.6))
            parts.append(transform_part(leaf, rot, (x, y, z + ph - 0.02)))
    return parts


def wardrobe(rng, w, d, h):
    """A tall w x d x h wardrobe: carcass on a plinth, 1-3 doors with handles, drawers at the bottom sometimes."""
    parts = [box((-w / 2, -d / 2, 0.08), (w / 2, d / 2, h)),
             box((-w / 2 + 0.03, -d / 2, 0.0), (w / 2 - 0.03, d / 2 - 0.04, 0.08))]
    n = int(rng.integers(1, 4))
    z0 = 0.1
    if rng.random() < 0.4:
        parts.append(box((-w / 2 + 0.02, d / 2, 0.1), (w / 2 - 0.02, d / 2 + 0.02, 0.35)))
        parts.append(box((-0.1, d / 2 + 0.02, 0.2), (0.1, d / 2 + 0.04, 0.23)))
        z0 = 0.38
    edges = np.linspace(-w / 2 + 0.02, w / 2 - 0.02, n + 1)
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        parts.append(box((a + 0.005, d / 2, z0), (b - 0.005, d / 2 + 0.02, h - 0.03)))
        hx = b - 0.06 if k % 2 == 0 else a + 0.06
        parts.append(box((hx - 0.012, d / 2 + 0.02, 0.9), (hx + 0.012, d / 2 + 0.045, 1.2)))
    if rng.random() < 0.5:
        parts += varied_clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(1, 3)))
    return parts


def bookcase(rng, w, d, h):
    """An open bookcase with rows of books of random widths and heights on each board, gaps, a leaning book and
    an ornament now and then."""
    t = 0.02
    parts = shelf(rng, w, d, h, int(rng.integers(3, 7)), clutter=False)
    boards = [p[0][0, 2] for p in parts[3:]]  # bottom z of each board
    for z0, z1 in zip(boards[:-1], boards[1:], strict=True):
        x, gap = -w / 2 + t, z1 - z0 - t
        while x < w / 2 - t - 0.05:
            if rng.random() < 0.12:  # a gap or an ornament
                x += rng.uniform(0.05, 0.2)
                continue
            bw, bh = rng.uniform(0.015, 0.06), min(gap - 0.01, rng.uniform(0.15, 0.32))
            bd = min(d - t, rng.uniform(0.14, 0.26))
            if bh <= 0.05 or x + bw > w / 2 - t:
                break
            book = box((0.0, -bd / 2, 0.0), (bw, bd / 2, bh))
            lean = rng.uniform(0.1, 0.35) if rng.random() < 0.05 else 0.0
            parts.append(transform_part(book, axis_matrix(1, lean), (x, -d / 2 + t + bd / 2, z0 + t)))
            x += bw + (bh * np.sin(lean) if lean else 0.002)
    return parts


def tv_stand(rng, w):
    """A low media cabinet with a flat TV on a foot (or none: a wall-mounted TV above), clutter beside it."""
    h, d = rng.uniform(0.35, 0.55), rng.uniform(0.35, 0.45)
    parts = cabinet(rng, w, d, h)[:1]
    n = int(rng.integers(2, 4))
    edges = np.linspace(-w / 2 + 0.02, w / 2 - 0.02, n + 1)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        parts.append(box((a + 0.01, d / 2, 0.05), (b - 0.01, d / 2 + 0.02, h - 0.04)))
    tw = min(w - 0.1, rng.uniform(0.8, 1.5))
    if rng.random() < 0.7:
        parts += [box((-0.15, -0.1, h), (0.15, 0.1, h + 0.02)), box((-0.03, -0.05, h), (0.03, -0.02, h + 0.12)),
                  box((-tw / 2, -0.05, h + 0.08), (tw / 2, -0.01, h + 0.08 + 0.56 * tw))]
    parts += varied_clutter(rng, tw / 2 - 0.05, w / 2, -d / 2, d / 2, h, int(rng.integers(0, 3)))
    return parts


def fridge(rng):
    """A tall fridge (0.6-0.8 m wide, 1.6-2.0 m high) with one or two doors and bar handles."""
    w, h, d = rng.uniform(0.6, 0.8), rng.uniform(1.6, 2.0), 0.65
    split = rng.uniform(0.55, 0.7) * h if rng.random() < 0.7 else None
    parts = [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2 - 0.05, h))]
    for z0, z1 in ((0.05, split - 0.01), (split + 0.01, h - 0.02)) if split else ((0.05, h - 0.02),):
        parts.append(box((-w / 2 + 0.01, d / 2 - 0.05, z0), (w / 2 - 0.01, d / 2, z1)))
        parts.append(box((w / 2 - 0.08, d / 2, z0 + 0.1), (w / 2 - 0.05, d / 2 + 0.04, min(z1 - 0.1, z0 + 0.6))))
    return parts


def filing_cabinet(rng, w=None):
    """A metal drawer cabinet (2-4 drawers with handles), clutter or a printer-sized box on top."""
    w = rng.uniform(0.4, 0.6) if w is None else w
    h, d = rng.uniform(0.6, 1.3), 0.55
    n = int(rng.integers(2, 5))
    parts = [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))]
    for z in np.linspace(0.03, h, n + 1)[:-1]:
        dz = (h - 0.03) / n
        parts.append(box((-w / 2 + 0.02, d / 2, z + 0.01), (w / 2 - 0.02, d / 2 + 0.015, z + dz - 0.01)))
        parts.append(box((-0.08, d / 2 + 0.015, z + dz * 0.7), (0.08, d / 2 + 0.035, z + dz * 0.7 + 0.025)))
    if rng.random() < 0.4:
        parts.append(box((-w / 2 + 0.03, -d / 2 + 0.05, h), (w / 2 - 0.03, d / 2 - 0.05, h + rng.uniform(0.15, 0.3))))
    else:
        parts += varied_clutter(rng, -w / 2, w / 2, -d / 2, d / 2, h, int(rng.integers(0, 4)))
    return parts


def crate(rng, w, d, h):
    """An open-topped crate (four walls and a bottom, 2 cm thick), sometimes with a box inside."""
    t = 0.02
    parts = [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, t)), box((-w / 2, -d / 2, 0.0), (w / 2, -d / 2 + t, h)),
             box((-w / 2, d / 2 - t, 0.0), (w / 2, d / 2, h)), box((-w / 2, -d / 2, 0.0), (-w / 2 + t, d / 2, h)),
             box((w / 2 - t, -d / 2, 0.0), (w / 2, d / 2, h))]
    if rng.random() < 0.5:
        parts.append(box((-w / 4, -d / 4, t), (w / 4, d / 4, h * rng.uniform(0.8, 1.4))))
    return parts


def radiator(rng, w, z0=0.15):
    """A panel radiator of vertical fins (4 cm pitch) on the wall at local -y, 0.4-0.7 m high."""
    h = rng.uniform(0.4, 0.7)
    n = max(3, int(w / 0.04))
    xs = np.linspace(-w / 2, w / 2 - 0.025, n)
    fins = [box((x, 0.0, z0), (x + 0.025, rng.uniform(0.06, 0.1), z0 + h)) for x in xs[:40]]
    return [*fins, box((-w / 2, 0.0, z0 + 0.03), (w / 2, 0.03, z0 + h - 0.03))]


def framed_picture(rng, w, h):
    """A picture / whiteboard / mirror: a thin panel in a frame of four bars 1.5-4 cm proud of the wall."""
    f, t = rng.uniform(0.02, 0.06), rng.uniform(0.015, 0.04)
    return [box((-w / 2, 0.0, 0.0), (w / 2, 0.01, h)),
            box((-w / 2, 0.0, 0.0), (w / 2, t, f)), box((-w / 2, 0.0, h - f), (w / 2, t, h)),
            box((-w / 2, 0.0, 0.0), (-w / 2 + f, t, h)), box((w / 2 - f, 0.0, 0.0), (w / 2, t, h))]


def window(rng, w, h):
    """A window on the wall: a pane 1 cm proud, a frame of bars, 0-2 mullions and a sill 10-20 cm deep."""
    f = rng.uniform(0.04, 0.08)
    parts = framed_picture(rng, w, h)
    for x in np.linspace(-w / 2, w / 2, int(rng.integers(1, 4)) + 1)[1:-1]:
        parts.append(box((x - f / 3, 0.0, 0.0), (x + f / 3, 0.04, h)))
    parts.append(box((-w / 2 - 0.05, 0.0, -0.04), (w / 2 + 0.05, rng.uniform(0.1, 0.2), 0.0)))
    return parts


def wall_shelf(rng, w):
    """A floating wall shelf (board on two brackets) with clutter on it."""
    d = rng.uniform(0.18, 0.3)
    parts = [box((-w / 2, 0.0, 0.0), (w / 2, d, 0.025))]
    for x in (-w / 2 + 0.1, w / 2 - 0.12):
        parts.append(box((x, 0.0, -0.15), (x + 0.02, d - 0.03, 0.0)))
    return parts + varied_clutter(rng, -w / 2, w / 2, 0.02, d, 0.025, int(rng.integers(1, 5)))


def varied_lamp(rng):
    """A floor lamp with a random base, pole height and shade (cone, cylinder or ball)."""
    h = rng.uniform(1.2, 1.8)
    parts = [cylinder((0.0, 0.0), 0.0, rng.uniform(0.12, 0.2), 0.03, 12), cylinder((0.0, 0.0), 0.03, 0.015, h, 6)]
    kind = rng.integers(3)
    if kind == 0:
        parts.append(frustum((0.0, 0.0), h - 0.1, rng.uniform(0.18, 0.25), rng.uniform(0.08, 0.14), 0.3, 14))
    elif kind == 1:
        parts.append(cylinder((0.0, 0.0), h - 0.05, rng.uniform(0.12, 0.2), 0.25, 14))
    else:
        parts.append(sphere((0.0, 0.0, h + 0.1), rng.uniform(0.12, 0.2), 6, 10))
    return parts
