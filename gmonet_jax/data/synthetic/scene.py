"""Procedural furnished rooms (:func:`build_scene`): the room shell, wall features, one of four furniture layouts
and floor clutter, as one triangle soup with an object id per triangle.

:func:`build_scene` runs in phases (:func:`_add_shell`, :func:`_add_wall_features`, the layout's ``_furnish_*``,
:func:`_add_floor_clutter`), all drawing from one generator in that order; a :class:`_Room` carries what the
phases share (size, soup, floor occupancy, the placement rules).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gmonet_jax.data.synthetic.furniture import (
    box_pile,
    cabinet,
    chair,
    floor_lamp,
    kitchen_unit,
    shelf,
    sofa,
    standing_panel,
    table,
)
from gmonet_jax.data.synthetic.mesh import TriangleSoup, box, cylinder, sphere

LAYOUTS = ("office", "storage", "living", "kitchen")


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

    def free(self, rect, margin=0.05) -> bool:
        x0, y0, x1, y1 = rect
        hx, hy = self.half
        if x0 < -hx or y0 < -hy or x1 > hx or y1 > hy:
            return False
        return all(x1 + margin <= a0 or a1 + margin <= x0 or y1 + margin <= b0 or b1 + margin <= y0
                   for a0, b0, a1, b1 in self.rects)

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

    def dark(self) -> bool:
        """Draw whether the next object returns little light."""
        return bool(self.rng.random() < self.dark_object_prob)

    def wall_length(self, wall) -> float:
        """Length of wall 0-3 (0 and 2 run along x)."""
        return self.size[0] if wall in (0, 2) else self.size[1]

    def try_place(self, parts_fn, rect, yaw, x, y, margin=0.05) -> bool:
        """When the footprint ``rect`` is free, take it and add ``parts_fn()`` turned by ``yaw`` at (x, y)."""
        if not self.floor.free(rect, margin):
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
            room.place_free(lambda r=r, h=h: [cylinder((0.0, 0.0), 0.0, r, h)], 2 * r, 2 * r)
        elif kind == "lamp":
            h = rng.uniform(1.2, 1.7)
            # tall items stand by the walls so the camera loop never passes through them
            room.place_wall(lambda h=h: floor_lamp(h), 0.36, 0.36)
        elif kind == "ball":
            r = rng.uniform(0.1, 0.35)
            room.place_free(lambda r=r: [sphere((0.0, 0.0, r), r)], 2 * r, 2 * r)
        elif kind == "box":
            w, d, h = rng.uniform(0.3, 0.8, size=3)
            room.place_free(lambda w=w, d=d, h=h: [box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))], w, d)
        elif kind == "pile":
            base = rng.uniform(0.35, 0.7)
            room.place_free(lambda base=base: box_pile(rng, base), base * 1.1, base * 1.1)
        else:
            w, h = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.6)
            room.place_wall(lambda w=w, h=h: standing_panel(w, h), w, 0.4)


def build_scene(rng: np.random.Generator, room_size: tuple[float, float] = (3.0, 8.0),
                dark_object_prob: float = 0.1, layout: str | None = None) -> Scene:
    """A random furnished room; ``layout`` one of :data:`LAYOUTS` (None: drawn from ``rng``)."""
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {LAYOUTS}")
    room = _Room(rng, room_size, dark_object_prob)
    _add_shell(room)
    _add_wall_features(room)
    layout = str(rng.choice(LAYOUTS)) if layout is None else layout
    _FURNISH[layout](room)
    _add_floor_clutter(room)
    return room.scene(layout)
