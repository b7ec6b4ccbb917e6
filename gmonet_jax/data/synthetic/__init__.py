"""Synthetic indoor benchmark: procedural rooms scanned by a virtual depth camera, in the 3DMatch layout.

The real 3DMatch training set cannot ship with the package, so this package builds a small dataset that behaves
like it - partial, noisy, overlapping depth fragments of cluttered rooms - and writes it in the GeoTransformer
on-disk layout so the *same* 3DMatch source reads it::

    <root>/data/train/<scene>/cloud_bin_<k>.npy        train and val scenes (float32 (N, 3), fragment frame)
    <root>/data/test/<scene>/cloud_bin_<k>.npy         test scenes
    <root>/metadata/{train,val,3DMatch,3DLoMatch}.pkl  list of dicts: frag_id0 (ref), frag_id1 (src), overlap,
                                                       pcd0, pcd1 (paths relative to data/), rotation (3, 3),
                                                       translation (3,), scene_name; ref = R @ src + t
    <root>/metadata/benchmarks/<3DMatch|3DLoMatch>/<scene>/{gt.log, gt.info, gt_overlap.log}
    <root>/synthetic_info.json                         generator version, config, splits, counts

Pipeline per scene (all numpy, vectorised; open3d only for ray casting):

1. :func:`build_scene` - a room (floor, walls, ceiling; 3-8 m) with doors, pictures, radiators, and furniture
   from one of four layouts (cycling with the scene index): ``office`` (a grid of identical desks and chairs:
   repetitive), ``storage`` (identical shelving units along two opposite walls: repetitive, mirror-symmetric),
   ``kitchen`` (a run of identical counter cabinets with wall cabinets above) and ``living`` (a random mix).
   Furniture stands on the floor; clutter (books, cartons, cups, bottles, balls, box piles) rests on table
   tops, counters, shelf boards or the floor.
   ``SyntheticConfig.scene_style="varied"`` builds less alike rooms instead: L-shapes, bump-outs (alcoves) and
   columns, windows, framed pictures, wall shelves, radiators, six layouts (:data:`VARIED_LAYOUTS`: office,
   storage, living, kitchen, bedroom, meeting) of a larger catalogue with randomised shapes (desks of three
   builds with monitors and laptops, L-desks, L-sofas with cushions, round tables, stools, swivel chairs, beds,
   wardrobes, bookcases, fridges, plants, crates) round a walkway kept clear for the camera, denser clutter.
2. :func:`camera_trajectory` - a hand-held-like loop around the room at 1.2-1.8 m, looking outwards at the
   walls or inwards across the room, with a slow yaw sweep, pitch and roll wobble; or
   (``trajectory="path"``) :func:`scan_path` - a slow hand-held walk through the free floor
   (:func:`free_space`), the view turning from one part of the room to the next, at most ``path_step_m`` and
   ``path_step_deg`` between consecutive fragments (real 3DMatch: ~0.2-0.4 m and ~5 degrees).
3. :meth:`Renderer.fragment` - ``frames_per_fragment`` depth frames (pinhole camera, all rays of the fragment in
   one ``RaycastingScene.cast_rays`` call), range-dependent axial noise (i.i.d. plus a smooth correlated
   field), dropped returns at grazing incidence,
   on "dark" objects and at random, fused (concatenated) in the camera frame of the fragment's first frame and
   reduced to the 3DMatch resolution: the *first* point of every occupied 2.5 cm voxel, grid
   ``floor(x / 0.025)`` (the rule that reproduces the published 3DMatch test fragments, see SOURCES.md).
4. Pairs: every fragment pair of a scene is screened with a subsampled overlap estimate, then measured with
   :func:`gmonet_jax.data.labels.overlap_ratio` (the loader's definition: fraction of src points with a ref
   point within 3.75 cm under the GT transform) and assigned to the 3DMatch band (> 30 %) or the 3DLoMatch band
   (10-30 %).

Everything is deterministic from ``SyntheticConfig.seed``: each scene draws from its own
``np.random.SeedSequence((seed, split, index))``, files carry no time stamps, pickles use protocol 4 with sorted
dict keys, and the JSON is written with sorted keys.

Modules (everything public is re-exported here, so ``from gmonet_jax.data import synthetic as syn`` is the API;
each is imported when one of its names is first read, so that the light :mod:`.config` - read by the commands'
``--help`` - comes without numpy, scipy and open3d):
:mod:`.config` (:class:`SyntheticConfig`, :class:`SyntheticLidarConfig`, layout constants), :mod:`.mesh` (box /
cylinder / sphere primitives, :class:`~.mesh.TriangleSoup`, :class:`~.mesh.RayCaster`; shared with :mod:`.lidar`),
:mod:`.furniture` (tables, chairs, shelves, cabinets, clutter), :mod:`.scene` (:func:`build_scene`),
:mod:`.render` (camera trajectory, :class:`Renderer`, voxel reduction), :mod:`.path` (free floor space, the
hand-held scanning path), :mod:`.pairs` (pair bands, ``gt.info``),
:mod:`.dataset` (scene and dataset generation, files, the default dataset), :mod:`.cache` (atomic directories,
the user cache; shared with the LiDAR generator), :mod:`.stats` (realism statistics, preview picture);
:mod:`.lidar` is the outdoor benchmark (streets, a spinning LiDAR, the KITTI layout), used as ``syn.lidar``
(its names are not re-exported: its ``DEFAULT_CONFIG``, ``generate_dataset``, ... are the outdoor ones).
"""

from __future__ import annotations

import importlib

#: submodule -> the public names it gives the package
_EXPORTS = {
    "cache": ("remove_stale_partials", "write_directory_atomically"),
    "config": (
        "DEFAULT_CONFIG", "DEMO_CONFIG", "INFO_FILE", "PICKLE_PROTOCOL", "SCENE_STYLES", "SYNTHETIC_VERSION",
        "SYNTHETIC_VERSION_V2", "SyntheticConfig", "TRAJECTORIES", "WORLDS", "WORLD_CONFIG",
    ),
    "dataset": (
        "default_cache_dir", "ensure_default_dataset", "generate_dataset", "generate_scene", "is_complete",
        "scene_names",
    ),
    "mesh": ("RayCaster", "TriangleSoup", "box", "cylinder", "sphere"),
    "pairs": ("information_matrix", "select_pairs"),
    "path": ("FreeSpace", "free_space", "scan_path", "walkable"),
    "render": ("Renderer", "camera_pose", "camera_trajectory", "voxel_first_point"),
    "scene": ("LAYOUTS", "Scene", "VARIED_LAYOUTS", "build_scene"),
    "stats": (
        "BANDS", "OVERLAP_BINS", "PLANAR_K", "PLANAR_THRESHOLD", "cloud_statistics", "pair_statistics",
        "planar_fraction", "real_statistics", "render_preview", "rotation_angle_deg", "synthetic_statistics",
    ),
}
_OWNER = {name: module for module, names in _EXPORTS.items() for name in names}
_SUBMODULES = (*_EXPORTS, "lidar")
__all__ = sorted(_OWNER)


def __getattr__(name: str):
    """A re-exported name (or a submodule), imported from its submodule on first use (PEP 562)."""
    if name in _OWNER:
        value = getattr(importlib.import_module(f"{__name__}.{_OWNER[name]}"), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__, *_SUBMODULES})
