"""Procedural furnished rooms (:func:`build_scene`): the room shell, wall features, one of four furniture layouts
and floor clutter, as one triangle soup with an object id per triangle.

:func:`build_scene` runs in phases (:func:`_add_shell`, :func:`_add_wall_features`, the layout's ``_furnish_*``,
:func:`_add_floor_clutter`), all drawing from one generator in that order; a :class:`_Room` carries what the
phases share (size, soup, floor occupancy, the placement rules). The ``"varied"`` style has phases of its own
(:func:`_add_room_shape`, :func:`_add_doors`, :func:`_reserve_walkway`, :func:`_add_columns`, the layout's
``_varied_*``, :func:`_add_wall_dressing`, :func:`_add_varied_clutter`); the ``"classic"`` phases are untouched
by it, so a classic room of a given seed is the same as ever.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gmonet_jax.data.synthetic import mesh
from gmonet_jax.data.synthetic.furniture import (
    bed,
    bookcase,
    box_pile,
    cabinet,
    chair,
    crate,
    cushioned_sofa,
    desk,
    filing_cabinet,
    floor_lamp,
    framed_picture,
    fridge,
    kitchen_unit,
    l_desk,
    office_chair,
    plant,
    radiator,
    round_table,
    shelf,
    sofa,
    standing_panel,
    stool,
    table,
    tv_stand,
    varied_clutter,
    varied_lamp,
    wall_shelf,
    wardrobe,
    window,
)
from gmonet_jax.data.synthetic.mesh import TriangleSoup, box

LAYOUTS = ("office", "storage", "living", "kitchen")
VARIED_LAYOUTS = ("office", "storage", "living", "kitchen", "bedroom", "meeting")
STYLES = ("classic", "varied")


@dataclass(frozen=True)
class Scene:
    """A procedural room: triangle soup + per-triangle object id and per-object darkness (world frame, z up).

    vertices (V, 3) float64, faces (F, 3) int64, face_object (F,) int64, object_dark (O,) bool,
    size (3,) room extent (x, y, z) centred at the origin in x/y with the floor at z = 0, layout name.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    object_dark: np.ndarray
    size: np.ndarray
    layout: str


class _Floor:
    """2-D occupancy of the floor as axis-aligned rectangles (rejection sampling of footprints)."""

    def __init__(self, half_x, half_y):
        self.half = (half_x, half_y)
        self.rects: list[tuple[float, float, float, float]] = []
        self.walkway: list[tuple[float, float, float, float]] = []  # kept clear of most things ("varied" rooms)

    def free(self, rect, margin=0.05, over_walkway=False) -> bool:
        x0, y0, x1, y1 = rect
        hx, hy = self.half
        if x0 < -hx or y0 < -hy or x1 > hx or y1 > hy:
            return False
        return all(x1 + margin <= a0 or a1 + margin <= x0 or y1 + margin <= b0 or b1 + margin <= y0
                   for a0, b0, a1, b1 in (self.rects if over_walkway else self.rects + self.walkway))

    def take(self, rect):
        self.rects.append(rect)


def _footprint(cx, cy, yaw, w, d):
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = (w * c + d * s) / 2, (w * s + d * c) / 2
    return (cx - ex, cy - ey, cx + ex, cy + ey)


def _wall_slot(rng, half, w, d, along=None, wall=None, gap=0.01):
    """Centre and yaw of a w x d footprint with its back against a wall (local +y points into the room)."""
    hx, hy = half
    wall = int(rng.integers(4)) if wall is None else wall
    length = 2 * hx if wall in (0, 2) else 2 * hy
    if along is None:
        along = rng.uniform(-length / 2 + w / 2, length / 2 - w / 2) if length > w else 0.0
    # wall 0: y = -hy (facing +y), 1: x = +hx (facing -x), 2: y = +hy (facing -y), 3: x = -hx (facing +x)
    if wall == 0:
        return along, -hy + d / 2 + gap, 0.0
    if wall == 1:
        return hx - d / 2 - gap, along, np.pi / 2
    if wall == 2:
        return -along, hy - d / 2 - gap, np.pi
    return -hx + d / 2 + gap, -along, -np.pi / 2



class _Room:
    """A room being built: its size (sx, sy, sz), the soup of its objects, the floor occupancy and the rules that
    place furniture. Construction draws the size; every method draws from ``rng`` in the order it is called."""

    def __init__(self, rng: np.random.Generator, room_size: tuple[float, float], dark_object_prob: float):
        self.rng = rng
        self.dark_object_prob = dark_object_prob
        sx, sy = rng.uniform(*room_size, size=2)
        sz = rng.uniform(2.5, 3.2)
        self.size = (sx, sy, sz)
        self.half = (sx / 2, sy / 2)
        self.soup = TriangleSoup()
        self.floor = _Floor(*self.half)
        # "varied" rooms only: the floor outline (counter-clockwise corners) and what hangs on or stands against
        # the walls as (footprint, z0, z1) boxes
        self.outline: list[np.ndarray] = [np.array(c, np.float64) for c in ((-self.half[0], -self.half[1]),
                                                                            (self.half[0], -self.half[1]),
                                                                            self.half,
                                                                            (-self.half[0], self.half[1]))]
        self.wall_items: list[tuple[tuple[float, float, float, float], float, float]] = []
        self.spots: list[tuple[float, float, float, float]] = []  # floor for central pieces (_reserve_walkway)

    def dark(self) -> bool:
        """Draw whether the next object returns little light."""
        return bool(self.rng.random() < self.dark_object_prob)

    def wall_length(self, wall) -> float:
        """Length of wall 0-3 (0 and 2 run along x)."""
        return self.size[0] if wall in (0, 2) else self.size[1]

    def try_place(self, parts_fn, rect, yaw, x, y, margin=0.05, over_walkway=False) -> bool:
        """When the footprint ``rect`` is free, take it and add ``parts_fn()`` turned by ``yaw`` at (x, y); only
        pieces ``over_walkway`` may stand on the walkway of a "varied" room."""
        if not self.floor.free(rect, margin, over_walkway):
            return False
        self.floor.take(rect)
        self.soup.add(parts_fn(), yaw, (x, y, 0.0), self.dark())
        return True

    def place_wall(self, parts_fn, w, d, tries=30, wall=None) -> bool:
        """A w x d piece with its back against a random (or the given) wall; up to ``tries`` random slots."""
        for _ in range(tries):
            x, y, yaw = _wall_slot(self.rng, self.half, w, d, wall=wall)
            if self.try_place(parts_fn, _footprint(x, y, yaw, w, d), yaw, x, y):
                return True
        return False

    def place_free(self, parts_fn, w, d, tries=30, yaw=None) -> bool:
        """A w x d piece anywhere on the floor (0.3 m from the walls), random yaw unless given."""
        hx, hy = self.half
        for _ in range(tries):
            a = self.rng.uniform(0, 2 * np.pi) if yaw is None else yaw
            x, y = self.rng.uniform(-hx + 0.3, hx - 0.3), self.rng.uniform(-hy + 0.3, hy - 0.3)
            if self.try_place(parts_fn, _footprint(x, y, a, w, d), a, x, y):
                return True
        return False

    def wall_run(self, wall, w, d, pitch, end_clearance, parts_fn):
        """Identical w x d units every ``pitch`` m along ``wall``, centred, as many as fit in its length less
        ``end_clearance``; a unit whose footprint is taken (the door) is left out."""
        n = max(1, int((self.wall_length(wall) - end_clearance) // pitch))
        for k in range(n):
            along = (k - (n - 1) / 2) * pitch
            x, y, yaw = _wall_slot(self.rng, self.half, w, d, along=along, wall=wall)
            self.try_place(parts_fn, _footprint(x, y, yaw, w, d), yaw, x, y, margin=0.0)

    # --- "varied" rooms: walls are the edges of ``outline`` (an L-shape, bump-outs), not just the four sides ---

    def segments(self, min_length=0.0) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]]:
        """Wall segments at least ``min_length`` long: (edge index, start, unit direction, inward normal,
        length); the outline is counter-clockwise, so the inward normal is the direction turned left."""
        out = []
        for i, a in enumerate(self.outline):
            b = self.outline[(i + 1) % len(self.outline)]
            length = float(np.linalg.norm(b - a))
            if length >= max(min_length, 1e-6):
                u = (b - a) / length
                out.append((i, a, u, np.array([-u[1], u[0]]), length))
        return out

    def pick_segment(self, w):
        """A random wall segment longer than ``w`` + 0.1 m (chance proportional to length), or None."""
        segs = self.segments(w + 0.1)
        if not segs:
            return None
        lengths = np.array([sg[4] for sg in segs])
        return segs[int(self.rng.choice(len(segs), p=lengths / lengths.sum()))]

    def segment_slot(self, seg, w, d, along=None, gap=0.01):
        """Centre and yaw of a w x d footprint with its back on ``seg`` (local +y into the room)."""
        _, a, u, n, length = seg
        if along is None:
            along = self.rng.uniform(w / 2, length - w / 2) if length > w else length / 2
        c = a + u * along + n * (d / 2 + gap)
        return float(c[0]), float(c[1]), float(np.arctan2(n[1], n[0]) - np.pi / 2)

    def wall_free(self, rect, z0, z1) -> bool:
        return all(rect[2] <= a0 or a1 <= rect[0] or rect[3] <= b0 or b1 <= rect[1] or z1 <= c0 or c1 <= z0
                   for (a0, b0, a1, b1), c0, c1 in self.wall_items)

    def place_segment(self, parts_fn, w, d, h=1.0, tries=30, seg=None, over_walkway=False) -> bool:
        """A w x d x h piece standing with its back against a random (or the given) wall segment."""
        for _ in range(tries):
            sg = self.pick_segment(w) if seg is None else seg
            if sg is None:
                return False
            x, y, yaw = self.segment_slot(sg, w, d)
            rect = _footprint(x, y, yaw, w, d)
            if self.wall_free(rect, 0.0, h) and self.try_place(parts_fn, rect, yaw, x, y, over_walkway=over_walkway):
                self.wall_items.append((rect, 0.0, h))
                return True
        return False

    def hang(self, parts_fn, w, z0, z1, tries=20, seg=None, dark=None) -> bool:
        """A w wide item on a wall segment between heights z0 and z1 (its local y = 0 on the wall, z = 0 at z0)."""
        for _ in range(tries):
            sg = self.pick_segment(w) if seg is None else seg
            if sg is None:
                return False
            x, y, yaw = self.segment_slot(sg, w, 0.0, gap=0.0)
            n = sg[3]
            rect = _footprint(x + 0.05 * n[0], y + 0.05 * n[1], yaw, w, 0.1)
            if self.wall_free(rect, z0, z1):
                self.wall_items.append((rect, z0, z1))
                self.soup.add(parts_fn(), yaw, (x, y, z0), self.dark() if dark is None else dark)
                return True
        return False

    def segment_run(self, seg, widths, d, heights, parts_fns, end_clearance=0.3):
        """Units of the given widths side by side along ``seg`` from a random start, as many as fit; a unit whose
        footprint is taken is left out."""
        _, a, u, n, length = seg
        room = length - 2 * end_clearance
        total = float(np.sum(widths))
        along = end_clearance + (self.rng.uniform(0.0, room - total) if room > total else 0.0)
        for w, h, fn in zip(widths, heights, parts_fns, strict=True):
            if along + w > length - end_clearance + 1e-9:
                break
            x, y, yaw = self.segment_slot(seg, w, d, along=along + w / 2)
            rect = _footprint(x, y, yaw, w, d)
            if self.wall_free(rect, 0.0, h) and self.try_place(fn, rect, yaw, x, y, margin=0.0):
                self.wall_items.append((rect, 0.0, h))
            along += w + 0.01

    def scene(self, layout: str) -> Scene:
        v, f, fo, dk = self.soup.arrays()
        return Scene(v, f, fo, dk, np.array(self.size), layout)


def _add_shell(room: _Room):
    """Floor, ceiling and four walls as six thick slabs (rays hit their inner faces): three objects."""
    (hx, hy), sz, t = room.half, room.size[2], 0.1
    room.soup.add([box((-hx - t, -hy - t, -t), (hx + t, hy + t, 0.0)),
                   box((-hx - t, -hy - t, sz), (hx + t, hy + t, sz + t))])
    room.soup.add([box((-hx - t, -hy - t, 0.0), (hx + t, -hy, sz)), box((-hx - t, hy, 0.0), (hx + t, hy + t, sz))])
    room.soup.add([box((-hx - t, -hy, 0.0), (-hx, hy, sz)), box((hx, -hy, 0.0), (hx + t, hy, sz))])


def _add_wall_features(room: _Room):
    """A door (its 1 m x 1 m floor in front kept free), 1-3 pictures / whiteboards (thin panels), maybe a
    radiator, and baseboards."""
    rng, (hx, hy), sz = room.rng, room.half, room.size[2]
    x, y, yaw = _wall_slot(rng, room.half, 0.9, 0.04, gap=0.0)
    room.soup.add([box((-0.45, -0.02, 0.0), (0.45, 0.02, 2.05))], yaw, (x, y, 0.0))
    room.floor.take(_footprint(x, y, yaw, 1.0, 1.0))
    for _ in range(int(rng.integers(1, 4))):
        w, h = rng.uniform(0.4, 1.6), rng.uniform(0.3, 1.0)
        x, y, yaw = _wall_slot(rng, room.half, w, 0.03, gap=0.0)
        z = rng.uniform(1.0, sz - h - 0.2)
        room.soup.add([box((-w / 2, -0.015, z), (w / 2, 0.015, z + h))], yaw, (x, y, 0.0), room.dark())
    if rng.random() < 0.6:
        w = rng.uniform(0.6, 1.2)
        x, y, yaw = _wall_slot(rng, room.half, w, 0.1, gap=0.0)
        room.soup.add([box((-w / 2, -0.05, 0.15), (w / 2, 0.05, 0.75))], yaw, (x, y, 0.0))
    room.soup.add([box((-hx, -hy, 0.0), (hx, -hy + 0.015, 0.08)), box((-hx, hy - 0.015, 0.0), (hx, hy, 0.08)),
                   box((-hx, -hy, 0.0), (-hx + 0.015, hy, 0.08)), box((hx - 0.015, -hy, 0.0), (hx, hy, 0.08))])


def _furnish_office(room: _Room):
    """A grid of identical desks with identical chairs (repetitive structure), cabinets by the walls."""
    rng, (sx, sy, _) = room.rng, room.size
    dw, dd, dh = rng.uniform(1.0, 1.4), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    nx = max(1, int((sx - 1.4) // (dw + 0.6)))
    ny = max(1, int((sy - 1.4) // (dd + 1.1)))
    xs = (np.arange(nx) - (nx - 1) / 2) * (dw + 0.6)
    ys = (np.arange(ny) - (ny - 1) / 2) * (dd + 1.1)
    for gx in xs:
        for gy in ys:
            if room.try_place(lambda: table(rng, dw, dd, dh), _footprint(gx, gy, 0.0, dw, dd + 0.7), 0.0, gx, gy):
                room.soup.add(chair(rng), np.pi, (gx + rng.uniform(-0.1, 0.1), gy + dd / 2 + 0.3, 0.0))
    for _ in range(int(rng.integers(1, 3))):
        room.place_wall(lambda: cabinet(rng, 0.8, 0.45, 1.1), 0.8, 0.47)


def _furnish_storage(room: _Room):
    """Identical shelving units side by side along two opposite walls (mirror-symmetric room), a table."""
    rng = room.rng
    w, d, h = rng.uniform(0.8, 1.1), rng.uniform(0.3, 0.4), rng.uniform(1.5, 2.1)
    boards = int(rng.integers(4, 6))
    walls = (0, 2) if rng.random() < 0.5 else (1, 3)
    for wall in walls:
        room.wall_run(wall, w, d, w + 0.02, 1.2, lambda: shelf(rng, w, d, h, boards))
    room.place_free(lambda: table(rng, 1.2, 0.7, 0.75), 1.2, 0.7)


def _furnish_kitchen(room: _Room):
    """A continuous counter run (identical base cabinets, cluttered worktops, wall cabinets above) on one or two
    walls, a table with chairs in the room."""
    rng = room.rng
    for wall in rng.permutation(4)[: int(rng.integers(1, 3))]:
        room.wall_run(int(wall), 0.6, 0.62, 0.6, 1.4, lambda: kitchen_unit(rng))
    room.place_free(lambda: table(rng, rng.uniform(0.8, 1.4), rng.uniform(0.7, 0.9), 0.75), 1.4, 0.9)
    for _ in range(int(rng.integers(2, 5))):
        room.place_free(lambda: chair(rng), 0.5, 0.55)


def _furnish_living(room: _Room):
    """A random mix: sofa, table, shelves, cabinets, chairs."""
    rng = room.rng
    room.place_wall(lambda: sofa(rng, rng.uniform(1.6, 2.2), 0.85), 2.2, 0.85)
    room.place_free(lambda: table(rng, rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), rng.uniform(0.4, 0.76)),
                    1.4, 0.9)
    for _ in range(int(rng.integers(1, 3))):
        w = rng.uniform(0.7, 1.1)
        room.place_wall(lambda w=w: shelf(rng, w, 0.35, rng.uniform(1.2, 2.0), int(rng.integers(3, 6))), w, 0.35)
    for _ in range(int(rng.integers(1, 3))):
        w = rng.uniform(0.5, 1.2)
        room.place_wall(lambda w=w: cabinet(rng, w, 0.5, rng.uniform(0.5, 1.0)), w, 0.52)
    for _ in range(int(rng.integers(1, 4))):
        room.place_free(lambda: chair(rng), 0.5, 0.55)


_FURNISH = {"office": _furnish_office, "storage": _furnish_storage, "living": _furnish_living,
            "kitchen": _furnish_kitchen}


def _add_floor_clutter(room: _Room):
    """6-13 free-standing items on the floor: bins, lamps, balls, boxes, box piles, a standing panel (screen)."""
    rng = room.rng
    for _ in range(int(rng.integers(6, 14))):
        kind = rng.choice(["bin", "lamp", "ball", "box", "pile", "panel"], p=[0.2, 0.1, 0.15, 0.2, 0.2, 0.15])
        if kind == "bin":
            r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 0.9)
            room.place_free(lambda r=r, h=h: [mesh.cylinder((0.0, 0.0), 0.0, r, h)], 2 * r, 2 * r)
        elif kind == "lamp":
            h = rng.uniform(1.2, 1.7)
            # tall items stand by the walls so the camera loop never passes through them
            room.place_wall(lambda h=h: floor_lamp(h), 0.36, 0.36)
        elif kind == "ball":
            r = rng.uniform(0.1, 0.35)
            room.place_free(lambda r=r: [mesh.sphere((0.0, 0.0, r), r)], 2 * r, 2 * r)
        elif kind == "box":
            w, d, h = rng.uniform(0.3, 0.8, size=3)
            room.place_free(lambda w=w, d=d, h=h: [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))], w, d)
        elif kind == "pile":
            base = rng.uniform(0.35, 0.7)
            room.place_free(lambda base=base: box_pile(rng, base), base * 1.1, base * 1.1)
        else:
            w, h = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.6)
            room.place_wall(lambda w=w, h=h: standing_panel(w, h), w, 0.4)


# --- the "varied" style (SyntheticConfig.scene_style): irregular rooms, six layouts, more kinds of things ------


def _add_room_shape(room: _Room):
    """Make the room less of a box: an L-shape (a floor-to-ceiling block in one corner, 40 % of the rooms at least
    3.5 m wide) and 0-2 bump-outs (chimney breasts, built-in cupboards; alcoves beside them); columns come later
    (:func:`_add_columns`). Each is a solid object; the outline keeps the walls' segments.
    They stop 2 cm below the ceiling, so that :func:`~gmonet_jax.data.synthetic.path.free_space`'s rays cast down
    from just below the ceiling hit their tops (from inside a solid reaching the ceiling they would hit the floor)."""
    rng, (hx, hy), (sx, sy, sz) = room.rng, room.half, room.size
    top = sz - 0.02
    if rng.random() < 0.4 and min(sx, sy) >= 3.5:
        nx, ny = rng.uniform(0.25, 0.45) * sx, rng.uniform(0.25, 0.45) * sy
        mx, my = float(rng.choice([-1.0, 1.0])), float(rng.choice([-1.0, 1.0]))
        poly = [(-hx, -hy), (hx, -hy), (hx, hy - ny), (hx - nx, hy - ny), (hx - nx, hy), (-hx, hy)]
        poly = [(mx * x, my * y) for x, y in poly]
        room.outline = [np.array(c) for c in (poly if mx * my > 0 else poly[::-1])]
        xs, ys = sorted((mx * (hx - nx), mx * hx)), sorted((my * (hy - ny), my * hy))
        room.soup.add([box((xs[0], ys[0], 0.0), (xs[1], ys[1], top))])
        room.floor.take((xs[0], ys[0], xs[1], ys[1]))
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        segs = room.segments(1.8)
        if not segs:
            break
        i, a, u, n, length = segs[int(rng.integers(len(segs)))]
        w, depth = rng.uniform(0.5, min(1.5, length - 1.0)), rng.uniform(0.25, 0.6)
        t0 = rng.uniform(0.4, length - w - 0.4)
        c = [a + u * t0, a + u * t0 + n * depth, a + u * (t0 + w) + n * depth, a + u * (t0 + w)]
        lo, hi = np.minimum(c[0], c[2]), np.maximum(c[0], c[2])  # its floor in the room
        rect = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        if not room.floor.free((rect[0] + 0.01, rect[1] + 0.01, rect[2] - 0.01, rect[3] - 0.01), margin=0.0):
            continue
        blo, bhi = np.minimum(c[0] - 0.1 * n, c[2]), np.maximum(c[0] - 0.1 * n, c[2])  # 0.1 m into the wall
        room.soup.add([box((blo[0], blo[1], 0.0), (bhi[0], bhi[1], top))])
        room.floor.take(rect)
        room.outline[i + 1: i + 1] = c


def _add_columns(room: _Room):
    """In rooms over 16 m^2, a third of the time 1-2 columns (round or square, 0.3-0.6 m) off the walkway, 1.2 m
    from the walls and 0.8 m from anything else; like the blocks of :func:`_add_room_shape` they stop 2 cm below
    the ceiling."""
    rng, (hx, hy), (sx, sy, sz) = room.rng, room.half, room.size
    if rng.random() < 0.35 and sx * sy >= 16:
        for _ in range(int(rng.integers(1, 3))):
            r = rng.uniform(0.15, 0.3)
            for _ in range(20):
                x, y = rng.uniform(-hx + 1.2, hx - 1.2), rng.uniform(-hy + 1.2, hy - 1.2)
                rect = (x - r, y - r, x + r, y + r)
                if room.floor.free(rect, margin=0.8):
                    room.floor.take(rect)
                    room.soup.add([mesh.cylinder((x, y), 0.0, r, sz - 0.02, 20)] if rng.random() < 0.5 else
                                  [box((x - r, y - r, 0.0), (x + r, y + r, sz - 0.02))])
                    break


def _reserve_walkway(room: _Room, cross: bool = False):
    """Keep a 1.5 m wide walkway clear for the hand-held camera (its 0.5 m clearance, planned at 0.6 m, fits): a
    ring whose middle is 1.45-1.75 m in from the walls (wall furniture fits behind it), or (``cross``, and in rooms
    under 4.2 m) a cross through the middle. The floor it leaves for tables, desk blocks and islands (inside the
    ring, or the cross's four quadrants) goes to ``room.spots``. Of 8 random placements the one least in the way
    of the L-shape's block, bump-outs and doors is taken. Large pieces (beds, L-sofas, chairs pulled up to a
    table) may stand on the walkway."""
    rng, (hx, hy) = room.rng, room.half
    h = 0.75

    def layout(m, x, y):
        if min(hx, hy) >= 2.1 and not cross:
            cx, cy = hx - min(m, min(hx, hy) - h), hy - min(m, min(hx, hy) - h)
            return ([(-cx - h, -cy - h, cx + h, -cy + h), (-cx - h, cy - h, cx + h, cy + h),
                     (-cx - h, -cy - h, -cx + h, cy + h), (cx - h, -cy - h, cx + h, cy + h)],
                    [(-cx + h, -cy + h, cx - h, cy - h)])
        return ([(-hx + 0.8, y - h, hx - 0.8, y + h), (x - h, -hy + 0.8, x + h, hy - 0.8)],
                [(x0, y0, x1, y1) for x0, x1 in ((-hx + 0.7, x - h), (x + h, hx - 0.7))
                 for y0, y1 in ((-hy + 0.7, y - h), (y + h, hy - 0.7))])

    def blocked(strips):  # floor area of the strips already taken (the L-shape's block, bump-outs, columns, doors)
        return sum(max(0.0, min(a1, b1) - max(a0, b0)) * max(0.0, min(a3, b3) - max(a2, b2))
                   for a0, a2, a1, a3 in strips for b0, b2, b1, b3 in room.floor.rects)

    # of 8 random placements the one least in the way of what already stands on the floor
    draws = [(rng.uniform(1.45, 1.75), rng.uniform(-0.25, 0.25) * hx, rng.uniform(-0.25, 0.25) * hy)
             for _ in range(8)]
    walkway, spots = min((layout(*d) for d in draws), key=lambda ws: blocked(ws[0]))
    room.floor.walkway += walkway
    room.spots = [r for r in spots if r[2] - r[0] > 0.3 and r[3] - r[1] > 0.3]


def _spot_for(room: _Room, w, d, pad, spots=None):
    """Centre and yaw (0 or pi/2) of a w x d piece with ``pad`` m of floor round it inside one of ``spots``
    (default ``room.spots``; a random one of those it fits in, at a random place there), or None."""
    rng = room.rng
    spots = room.spots if spots is None else spots
    fits = [(r, yaw, ex, ey) for r in spots for yaw, ex, ey in ((0.0, w, d), (np.pi / 2, d, w))
            if r[2] - r[0] >= ex + 2 * pad and r[3] - r[1] >= ey + 2 * pad]
    if not fits:
        return None
    (x0, y0, x1, y1), yaw, ex, ey = fits[int(rng.integers(len(fits)))]
    return (rng.uniform(x0 + pad + ex / 2, x1 - pad - ex / 2), rng.uniform(y0 + pad + ey / 2, y1 - pad - ey / 2),
            yaw)


def _add_doors(room: _Room):
    """1-2 doors (leaf, architrave, handle) on wall segments, the floor in front of each kept free."""
    rng = room.rng
    for _ in range(1 + int(rng.random() < 0.3)):
        w, h = rng.uniform(0.8, 1.0), rng.uniform(2.0, 2.1)
        sg = room.pick_segment(w + 0.3)
        if sg is None:
            return
        x, y, yaw = room.segment_slot(sg, w + 0.2, 0.0, gap=0.0)
        rect = _footprint(x + 0.5 * sg[3][0], y + 0.5 * sg[3][1], yaw, w + 0.2, 1.0)
        if not room.floor.free(rect, margin=0.0):
            continue
        f, t = rng.uniform(0.05, 0.09), rng.uniform(0.015, 0.03)
        hs = 1.0 if rng.random() < 0.5 else -1.0
        room.soup.add([box((-w / 2, 0.0, 0.0), (w / 2, 0.035, h)),
                       box((-w / 2 - f, 0.0, 0.0), (-w / 2, t, h + f)), box((w / 2, 0.0, 0.0), (w / 2 + f, t, h + f)),
                       box((-w / 2, 0.0, h), (w / 2, t, h + f)),
                       box((hs * (w / 2 - 0.12), 0.035, 1.0), (hs * (w / 2 - 0.02), 0.075, 1.03))], yaw, (x, y, 0.0),
                      room.dark())
        room.floor.take(rect)
        room.wall_items.append((_footprint(x + 0.05 * sg[3][0], y + 0.05 * sg[3][1], yaw, w + 0.2, 0.1), 0.0,
                                h + f))


def _add_wall_dressing(room: _Room):
    """After the furniture: 0-2 windows, 1-5 framed pictures / whiteboards / mirrors, 0-2 wall shelves, a wall
    clock, 0-2 radiators, a pipe in a corner, and baseboards along every wall segment."""
    rng, sz = room.rng, room.size[2]
    for _ in range(int(rng.integers(0, 3))):
        w, h = rng.uniform(0.6, 1.8), rng.uniform(0.8, 1.4)
        z0 = rng.uniform(0.8, max(0.81, sz - h - 0.25))
        room.hang(lambda w=w, h=h: window(rng, w, h), w + 0.1, z0 - 0.05, z0 + h)
    for _ in range(int(rng.integers(1, 6))):
        w, h = rng.uniform(0.3, 1.6), rng.uniform(0.25, 1.1)
        z0 = rng.uniform(0.9, max(0.91, sz - h - 0.2))
        room.hang(lambda w=w, h=h: framed_picture(rng, w, h), w, z0, z0 + h)
    for _ in range(int(rng.integers(0, 3))):
        w, z0 = rng.uniform(0.5, 1.4), rng.uniform(1.1, 1.8)
        room.hang(lambda w=w: wall_shelf(rng, w), w, z0 - 0.15, z0 + 0.4)
    if rng.random() < 0.4:
        r = rng.uniform(0.12, 0.22)
        face = mesh.axis_matrix(0, -np.pi / 2)  # the cylinder's axis from z to +y (out of the wall)
        room.hang(lambda r=r: [mesh.transform_part(mesh.cylinder((0.0, 0.0), 0.0, r, 0.04, 20), face, (0.0, 0.0, r))],
                  2 * r, 1.7, 1.7 + 2 * r)
    for _ in range(int(rng.integers(0, 3))):
        w = rng.uniform(0.5, 1.4)
        room.hang(lambda w=w: radiator(rng, w, 0.0), w, 0.12, 0.85)
    if rng.random() < 0.3:
        k = int(rng.integers(len(room.outline)))
        c, r = room.outline[k], rng.uniform(0.025, 0.06)
        (_, _, u0, n0, _), (_, _, _, n1, _) = room.segments()[k - 1], room.segments()[k]
        p = c + (n0 + n1) * (r + 0.03)
        rect = (p[0] - r, p[1] - r, p[0] + r, p[1] + r)
        # a room corner (the outline turns left there: the next wall's normal is the reverse of this one's
        # direction), not the outer corner of an L-shape or bump-out
        if np.dot(u0, n1) < -0.5 and room.floor.free(rect, margin=0.0):
            room.floor.take(rect)
            room.soup.add([mesh.cylinder((p[0], p[1]), 0.0, r, sz - 0.02, 12)])
    parts = []
    for _, a, u, n, length in room.segments():
        lo, hi = np.minimum(a, a + u * length + n * 0.015), np.maximum(a, a + u * length + n * 0.015)
        parts.append(box((lo[0], lo[1], 0.0), (hi[0], hi[1], 0.08)))
    room.soup.add(parts)


def _chairs_around(room: _Room, x, y, hw, hd, n, fn):
    """``n`` chairs around a (2 hw) x (2 hd) table at (x, y), spread over its sides, each facing it (roughly)."""
    rng = room.rng
    for k in range(n):
        a = 2 * np.pi * k / n + rng.uniform(-0.15, 0.15)
        dx, dy = np.cos(a), np.sin(a)
        sc = 1.0 / max(abs(dx) / hw, abs(dy) / hd)  # onto the table's edge
        cx, cy = x + dx * (sc + 0.3), y + dy * (sc + 0.3)
        yaw = float(np.arctan2(dy, dx) + np.pi / 2 + rng.uniform(-0.5, 0.5))  # back rest (local -y) outwards
        room.try_place(fn, (cx - 0.25, cy - 0.25, cx + 0.25, cy + 0.25), yaw, cx, cy, margin=0.02,
                       over_walkway=True)


def _varied_table(room: _Room, w, d, h, chairs, fn_chair) -> bool:
    """A rectangular (or, 40 % of the time, round) table with ``chairs`` chairs round it in one of the room's
    spots, made up to 40 % smaller when it does not fit; failing that, anywhere 0.7 m from the walls, over the
    walkway (a room too narrow for spots beside its walkway)."""
    rng = room.rng
    hx, hy = room.half
    rnd = rng.random() < 0.4
    anywhere = [(-hx + 0.7, -hy + 0.7, hx - 0.7, hy - 0.7)]
    for scale, spots in ((1.0, None), (0.8, None), (0.6, None), (0.8, anywhere), (0.6, anywhere)):
        tw, td = (min(w, d) * scale,) * 2 if rnd else (w * scale, d * scale)
        spot = _spot_for(room, tw, td, 0.65, spots)
        if spot is None:
            continue
        x, y, yaw = spot
        fn = (lambda r=tw / 2: round_table(rng, r, h)) if rnd else (lambda tw=tw, td=td: table(rng, tw, td, h))
        rect = _footprint(x, y, yaw, tw, td)
        if room.try_place(fn, rect, yaw, x, y, over_walkway=spots is not None):
            _chairs_around(room, x, y, (rect[2] - rect[0]) / 2, (rect[3] - rect[1]) / 2, chairs, fn_chair)
            return True
    return False


def _varied_office(room: _Room):
    """In each spot a block of desks (three builds, monitors / laptops; a desk left out now and then) with swivel
    or plain chairs at random angles; by the walls an L-desk, filing cabinets, bookcases, a whiteboard."""
    rng = room.rng
    dw, dd, dh = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    unit = dd + 0.8  # a desk and its chair
    for x0, y0, x1, y1 in room.spots:
        gx, gy = rng.uniform(0.3, 0.8), rng.uniform(0.1, 0.6)
        nx, ny = int((x1 - x0 + gx) // (dw + gx)), int((y1 - y0 + gy) // (unit + gy))
        side = float(rng.choice([-1.0, 1.0]))  # the chairs on the +y (1) or -y side of the desks
        for ux in (x0 + x1) / 2 + (np.arange(nx) - (nx - 1) / 2) * (dw + gx):
            for uy in (y0 + y1) / 2 + (np.arange(ny) - (ny - 1) / 2) * (unit + gy):
                if rng.random() < 0.12:
                    continue
                y = uy - side * 0.4
                turn = 0.0 if side > 0 else np.pi
                if room.try_place(lambda: desk(rng, dw, dd, dh), _footprint(ux, uy, 0.0, dw, unit), turn, ux, y):
                    fn = (lambda: office_chair(rng)) if rng.random() < 0.75 else (lambda: chair(rng))
                    room.soup.add(fn(), turn + np.pi + rng.uniform(-0.8, 0.8),
                                  (ux + rng.uniform(-0.2, 0.2), y + side * (dd / 2 + rng.uniform(0.25, 0.45)), 0.0),
                                  room.dark())
    if rng.random() < 0.5:
        w, depth = rng.uniform(1.4, 1.8), rng.uniform(1.2, 1.6)
        room.place_segment(lambda: l_desk(rng, w, depth, 0.7), w, depth, 1.2, over_walkway=True)
    for _ in range(int(rng.integers(1, 4))):
        w = rng.uniform(0.4, 0.9)
        room.place_segment(lambda w=w: filing_cabinet(rng, w), w, 0.57, 1.4)
    for _ in range(int(rng.integers(0, 3))):
        w, h = rng.uniform(0.6, 1.2), rng.uniform(1.2, 2.2)
        room.place_segment(lambda w=w, h=h: bookcase(rng, w, 0.32, h), w, 0.32, h)
    if rng.random() < 0.4:
        w, h = rng.uniform(1.0, 1.8), rng.uniform(0.9, 1.2)
        room.place_segment(lambda w=w, h=h: standing_panel(w, h), w, 0.4, h + 0.1)


def _varied_storage(room: _Room):
    """Shelving units of mixed widths and heights along 1-3 walls, crates and boxes on them and about, a rack
    down the middle of larger rooms, a work table."""
    rng = room.rng
    segs = room.segments(1.5)
    for k in rng.permutation(len(segs))[: int(rng.integers(1, 4))]:
        sg = segs[int(k)]
        n = int(sg[4] // 0.6) + 1
        widths = rng.uniform(0.6, 1.2, n)
        heights = rng.uniform(1.3, 2.3, n)
        depth = rng.uniform(0.35, 0.5)
        fns = [lambda w=w, h=h, depth=depth: _stocked_shelf(rng, w, depth, h)
               for w, h in zip(widths, heights, strict=True)]
        room.segment_run(sg, widths, depth, heights, fns)
    if rng.random() < 0.6:  # a double-sided rack in the middle
        w, h, d = rng.uniform(1.5, 3.0), rng.uniform(1.2, 1.8), rng.uniform(0.5, 0.8)
        spot = _spot_for(room, w, d, 0.1)
        if spot is not None:
            x, y, yaw = spot
            half = d / 2
            room.try_place(lambda: [mesh.transform_part(p, None, (0.0, -half / 2, 0.0)) for p in
                                    _stocked_shelf(rng, w, half, h)] +
                           [mesh.transform_part(p, mesh.axis_matrix(2, np.pi), (0.0, half / 2, 0.0)) for p in
                            _stocked_shelf(rng, w, half, h)], _footprint(x, y, yaw, w, d), yaw, x, y)
    if rng.random() < 0.7:
        w, d = rng.uniform(1.2, 2.0), rng.uniform(0.6, 0.9)
        room.place_segment(lambda: table(rng, w, d, rng.uniform(0.8, 0.95)), w, d, 1.0)


def _stocked_shelf(rng, w, d, h):
    """A shelving unit whose boards carry crates, cartons, box piles or clutter (the back at local -y)."""
    boards = int(rng.integers(3, 6))
    parts = shelf(rng, w, d, h, boards, clutter=False)
    levels = np.linspace(0.05, h - 0.025, boards)
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        x = -w / 2 + 0.03
        while x < w / 2 - 0.15:
            bw = min(rng.uniform(0.1, 0.45), w / 2 - 0.03 - x)
            bh = min(z1 - z0 - 0.05, rng.uniform(0.08, 0.4))
            bd = rng.uniform(0.5, 0.95) * (d - 0.03)
            kind = rng.random()
            if bh > 0.05 and kind < 0.45:
                parts.append(box((x, -d / 2 + 0.03, z0 + 0.025), (x + bw, -d / 2 + 0.03 + bd, z0 + 0.025 + bh)))
            elif bh > 0.08 and kind < 0.65:
                parts += [mesh.transform_part(p, None, (x + bw / 2, 0.0, z0 + 0.025))
                          for p in crate(rng, bw, d - 0.04, bh)]
            elif kind < 0.85:
                parts += varied_clutter(rng, x, x + bw, -d / 2 + 0.03, d / 2, z0 + 0.025, 1)
            x += bw + rng.uniform(0.01, 0.12)
    return parts


def _varied_living(room: _Room):
    """A sofa (L-shaped 40 % of the time) and armchairs, a round or rectangular coffee table, a TV stand, a
    bookcase, side tables, lamps and plants."""
    rng = room.rng
    w, d = rng.uniform(1.6, 2.6), rng.uniform(0.8, 1.0)
    ret = rng.uniform(0.6, 1.0) if rng.random() < 0.4 else 0.0
    room.place_segment(lambda: cushioned_sofa(rng, w, d, ret), w, d + ret, 1.0, over_walkway=d + ret > 1.0)
    for _ in range(int(rng.integers(0, 3))):
        aw = rng.uniform(0.75, 1.0)
        room.place_free(lambda aw=aw: cushioned_sofa(rng, aw, rng.uniform(0.75, 0.9)), aw, 0.9)
    if rng.random() < 0.5:
        r = rng.uniform(0.35, 0.55)
        room.place_free(lambda r=r: round_table(rng, r, rng.uniform(0.35, 0.5)), 2 * r, 2 * r)
    else:
        tw, td = rng.uniform(0.8, 1.3), rng.uniform(0.5, 0.8)
        room.place_free(lambda: table(rng, tw, td, rng.uniform(0.35, 0.5)), tw, td)
    tw = rng.uniform(1.0, 1.8)
    room.place_segment(lambda: tv_stand(rng, tw), tw, 0.47, 1.5)
    for _ in range(int(rng.integers(1, 3))):
        w, h = rng.uniform(0.6, 1.2), rng.uniform(1.0, 2.1)
        room.place_segment(lambda w=w, h=h: bookcase(rng, w, 0.32, h), w, 0.32, h)
    for _ in range(int(rng.integers(0, 3))):
        r = rng.uniform(0.2, 0.3)
        room.place_free(lambda r=r: round_table(rng, r, rng.uniform(0.45, 0.65)), 2 * r, 2 * r)
    for _ in range(int(rng.integers(0, 3))):
        room.place_segment(lambda: varied_lamp(rng), 0.45, 0.45, 1.9)


def _varied_kitchen(room: _Room):
    """Counter runs (with gaps left by the door) on 1-2 walls, a fridge, an island with stools in larger rooms,
    and a round or rectangular table with chairs or stools."""
    rng = room.rng
    segs = room.segments(1.5)
    for k in rng.permutation(len(segs))[: int(rng.integers(1, 3))]:
        sg = segs[int(k)]
        n = int((sg[4] - 0.4) // 0.61)
        fns = [lambda: kitchen_unit(rng) if rng.random() < 0.75 else cabinet(rng, 0.6, 0.6, 0.93)] * n
        room.segment_run(sg, [0.6] * n, 0.62, [2.2] * n, fns, end_clearance=0.2)
    room.place_segment(lambda: fridge(rng), 0.8, 0.7, 2.0)
    if rng.random() < 0.5:  # an island with stools along one side
        w = rng.uniform(1.2, 2.0)
        spot = _spot_for(room, w, 1.7, 0.1)
        if spot is not None:
            x, y, yaw = spot
            top = [box((-w / 2 - 0.05, -0.85, 0.9), (w / 2 + 0.05, 0.05, 0.94)),
                   box((-w / 2, -0.7, 0.0), (w / 2, -0.1, 0.9))]
            stools = [mesh.transform_part(p, None, (sx_, 0.45, 0.0)) for sx_ in
                      np.linspace(-w / 2 + 0.25, w / 2 - 0.25, max(1, int(w // 0.55))) for p in stool(rng)]
            room.try_place(lambda: top + stools + varied_clutter(rng, -w / 2, w / 2, -0.85, 0.05, 0.94, 3),
                           _footprint(x, y, yaw, w, 1.7), yaw, x, y)
    fn_chair = (lambda: stool(rng)) if rng.random() < 0.3 else (lambda: chair(rng))
    _varied_table(room, rng.uniform(0.8, 1.6), rng.uniform(0.7, 1.0), 0.75, int(rng.integers(2, 6)), fn_chair)


def _varied_bedroom(room: _Room):
    """A bed (single or double) with nightstands against a wall, a wardrobe, a dresser with a mirror, a desk and
    chair, a laundry basket."""
    rng = room.rng
    bw, bl = float(rng.choice([0.9, 1.2, 1.4, 1.6, 1.8])) + rng.uniform(0.0, 0.1), rng.uniform(1.95, 2.15)
    ns = rng.uniform(0.4, 0.55) if rng.random() < 0.8 else 0.0
    gw = bw + 2 * (ns + 0.05) if ns else bw

    def bed_group():
        parts = bed(rng, bw, bl)
        if ns:
            for sx in (-1, 1):
                nh = rng.uniform(0.45, 0.65)
                parts += [mesh.transform_part(p, None, (sx * (bw / 2 + 0.05 + ns / 2), -bl / 2 + ns / 2, 0.0))
                          for p in cabinet(rng, ns, ns, nh)]
        return parts

    room.place_segment(bed_group, gw, bl, 1.3, over_walkway=True)
    w = rng.uniform(0.8, 2.0)
    room.place_segment(lambda: wardrobe(rng, w, 0.6, rng.uniform(1.8, 2.3)), w, 0.62, 2.3)
    if rng.random() < 0.6:
        w = rng.uniform(0.8, 1.4)
        room.place_segment(lambda: cabinet(rng, w, 0.45, rng.uniform(0.7, 0.9)), w, 0.47, 0.9)
    if rng.random() < 0.6:
        w = rng.uniform(1.0, 1.4)
        room.place_segment(lambda: desk(rng, w, 0.6, 0.74), w, 0.6, 1.1)
        room.place_free(lambda: office_chair(rng) if rng.random() < 0.5 else chair(rng), 0.55, 0.55)
    if rng.random() < 0.5:
        room.place_free(lambda: [mesh.frustum((0.0, 0.0), 0.0, 0.18, 0.22, rng.uniform(0.4, 0.6), 14)], 0.45, 0.45)


def _varied_meeting(room: _Room):
    """A large rectangular or round table with chairs all round (pushed back at random angles), a sideboard, a TV
    stand or a whiteboard, plants."""
    rng = room.rng
    hx, hy = room.half
    big = max(room.spots, key=lambda r: (r[2] - r[0]) * (r[3] - r[1]), default=None)
    if big is None or min(big[2] - big[0], big[3] - big[1]) < 2.0:  # no spot for it: the room's middle
        big = (-hx + 0.7, -hy + 0.7, hx - 0.7, hy - 0.7)
    long, short = sorted((big[2] - big[0], big[3] - big[1]), reverse=True)
    w, d = min(rng.uniform(1.6, 3.6), long - 1.3), min(rng.uniform(0.9, 1.3), short - 1.3)
    fn = (lambda: office_chair(rng)) if rng.random() < 0.6 else (lambda: chair(rng))
    if w > 0.8 and d > 0.6:
        _varied_table(room, w, d, rng.uniform(0.72, 0.76), int(np.clip(round((w + d) / 0.6), 3, 12)), fn)
    w = rng.uniform(1.2, 2.0)
    room.place_segment(lambda: cabinet(rng, w, 0.45, rng.uniform(0.7, 0.95)), w, 0.47, 1.0)
    if rng.random() < 0.5:
        tw = rng.uniform(1.0, 1.8)
        room.place_segment(lambda: tv_stand(rng, tw), tw, 0.47, 1.5)
    else:
        pw, ph = rng.uniform(1.0, 1.8), rng.uniform(0.9, 1.2)
        room.place_segment(lambda: standing_panel(pw, ph), pw, 0.4, ph + 0.1)


_FURNISH_VARIED = {"office": _varied_office, "storage": _varied_storage, "living": _varied_living,
                   "kitchen": _varied_kitchen, "bedroom": _varied_bedroom, "meeting": _varied_meeting}


def _add_varied_clutter(room: _Room):
    """Floor clutter off the walkway at about 0.2-0.45 items per m^2 (5-16): bins, buckets, balls, bags, boxes of
    0.1-0.9 m at any angle, box piles, crates, stools, plants, lamps and screens (the tall ones by the walls)."""
    rng = room.rng
    area = room.size[0] * room.size[1]
    kinds = ["bin", "bucket", "ball", "bag", "box", "pile", "crate", "stool", "plant", "lamp", "panel"]
    p = np.array([0.1, 0.06, 0.08, 0.08, 0.2, 0.1, 0.08, 0.07, 0.12, 0.05, 0.06])
    for _ in range(int(np.clip(area * rng.uniform(0.2, 0.45), 5, 16))):
        kind = rng.choice(kinds, p=p / p.sum())
        if kind == "bin":
            r, h = rng.uniform(0.1, 0.3), rng.uniform(0.25, 0.9)
            room.place_free(lambda r=r, h=h: [mesh.cylinder((0.0, 0.0), 0.0, r, h)], 2 * r, 2 * r)
        elif kind == "bucket":
            r, h = rng.uniform(0.1, 0.25), rng.uniform(0.2, 0.6)
            room.place_free(lambda r=r, h=h: [mesh.frustum((0.0, 0.0), 0.0, r, r * rng.uniform(0.4, 1.4), h)],
                            2.8 * r, 2.8 * r)
        elif kind == "ball":
            r = rng.uniform(0.08, 0.35)
            room.place_free(lambda r=r: [mesh.sphere((0.0, 0.0, r), r)], 2 * r, 2 * r)
        elif kind == "bag":
            a, b, c = rng.uniform(0.15, 0.35), rng.uniform(0.1, 0.25), rng.uniform(0.15, 0.3)
            room.place_free(lambda a=a, b=b, c=c: [mesh.ellipsoid((0.0, 0.0, c), (a, b, c))], 2 * a, 2 * b)
        elif kind == "box":
            w, d, h = np.exp(rng.uniform(np.log(0.1), np.log(0.9), 3))
            room.place_free(lambda w=w, d=d, h=h: [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))], w, d)
        elif kind == "pile":
            base = rng.uniform(0.3, 0.8)
            room.place_free(lambda base=base: box_pile(rng, base), base * 1.1, base * 1.1)
        elif kind == "crate":
            w, d, h = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.5)
            room.place_free(lambda w=w, d=d, h=h: crate(rng, w, d, h), w, d)
        elif kind == "stool":
            room.place_free(lambda: stool(rng), 0.45, 0.45)
        elif kind == "plant":
            room.place_segment(lambda: plant(rng), 0.6, 0.6, 2.0) if rng.random() < 0.5 else \
                room.place_free(lambda: plant(rng), 0.6, 0.6)
        elif kind == "lamp":
            room.place_segment(lambda: varied_lamp(rng), 0.45, 0.45, 1.9)
        else:
            w, h = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.6)
            room.place_segment(lambda w=w, h=h: standing_panel(w, h), w, 0.4, h + 0.1)


def build_scene(rng: np.random.Generator, room_size: tuple[float, float] = (3.0, 8.0),
                dark_object_prob: float = 0.1, layout: str | None = None, style: str = "classic") -> Scene:
    """A random furnished room.

    style: ``"classic"`` (the original rooms: a box, :data:`LAYOUTS`; byte-identical to the first release) or
    ``"varied"`` (:func:`_add_room_shape`, doors, one of :data:`VARIED_LAYOUTS` with the larger furniture
    catalogue, wall dressing, denser floor clutter). layout: one of the style's layouts (None: drawn from ``rng``).
    """
    if style not in STYLES:
        raise ValueError(f"unknown scene style {style!r}; choose one of {STYLES}")
    layouts = LAYOUTS if style == "classic" else VARIED_LAYOUTS
    if layout is not None and layout not in layouts:
        raise ValueError(f"unknown layout {layout!r} for style {style!r}; choose one of {layouts}")
    room = _Room(rng, room_size, dark_object_prob)
    _add_shell(room)
    if style == "classic":
        _add_wall_features(room)
        layout = str(rng.choice(LAYOUTS)) if layout is None else layout
        _FURNISH[layout](room)
        _add_floor_clutter(room)
        return room.scene(layout)
    _add_room_shape(room)
    _add_doors(room)
    layout = str(rng.choice(VARIED_LAYOUTS)) if layout is None else layout
    _reserve_walkway(room, cross=layout == "office")  # an office: desk blocks either side of a cross
    _add_columns(room)
    _FURNISH_VARIED[layout](room)
    _add_wall_dressing(room)
    _add_varied_clutter(room)
    return room.scene(layout)
