"""What the synthetic benchmarks generate - indoor rooms (:class:`SyntheticConfig`) and outdoor LiDAR streets
(:class:`SyntheticLidarConfig`) - and the names of the indoor on-disk layout.

Light on purpose (the standard library only): the commands' parsers read the defaults here for their --help.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Any

from gmonet_jax.common import Replaceable

SYNTHETIC_VERSION = "v1"
"""Version of a dataset made with the original generator settings (``trajectory="loop"``,
``scene_style="classic"``): its files are byte-identical to those of the first release."""
SYNTHETIC_VERSION_V2 = "v2"
"""Version of a dataset that uses any of the later options (the hand-held ``"path"`` trajectory, ``"varied"``
rooms); see :attr:`SyntheticConfig.version`."""
TRAJECTORIES = ("loop", "path")
SCENE_STYLES = ("classic", "varied")
PICKLE_PROTOCOL = 4
INFO_FILE = "synthetic_info.json"
SPLITS = ("train", "val", "test")
SPLIT_DIR = {"train": "train", "val": "train", "test": "test"}  # GeoTransformer keeps val scenes in data/train


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Counts are per split / per scene; lengths in metres, angles in degrees.

    Attributes:
      seed: master seed; the same seed gives byte-identical files.
      train_scenes, val_scenes, test_scenes: scenes per split (a scene is in exactly one split).
      fragments_per_scene: fragments rendered along each scene's trajectory.
      frames_per_fragment: depth frames fused into one fragment.
      image_width, image_height: depth image size (pixels); the focal length keeps ``fov_deg``.
      fov_deg: horizontal field of view (Kinect v1: 57 degrees).
      min_range, max_range: depth returns outside [min, max] are dropped (m).
      noise_sigma0, noise_sigma_quad: axial noise sigma(z) = sigma0 + quad * (z - 0.4)**2 (m), i.i.d. per pixel.
      noise_correlated: amplitude (in units of sigma(z)) of an extra smooth noise field per frame (wavelengths of
        4-24 pixels), the correlated part of real depth error; 0 disables it.
      grazing_start_deg, grazing_stop_deg: drop probability rises linearly from 0 to 1 between these incidence
        angles (angle between the ray and the surface normal).
      dropout: probability of a random missing return per pixel.
      dark_object_prob, dark_dropout: fraction of objects that return little light, and their drop probability.
      voxel_size: 3DMatch reduction voxel (first point per occupied voxel).
      overlap_radius: radius of the overlap ratio (the loader's ``DataConfig.overlap_radius``).
      high_band, low_band: [lo, hi) overlap bands of the 3DMatch-like and 3DLoMatch-like pair lists.
      max_pairs_per_band: at most this many pairs per scene and band (a seeded random subset).
      room_size: (min, max) room side length.
      loops: how many times the trajectory circles the room over all fragments of a scene.
      fragment_sweep: spacing of a fragment's frames along the trajectory, in units of 1/frames_per_fragment
        of the spacing between consecutive fragments (2.0: a fragment sweeps about twice the fragment spacing,
        so fragment k shares about half its frames' viewpoints with fragment k + 1).
      trajectory: ``"loop"`` (the original: an ellipse around the room, ``loops`` times over the scene's
        fragments; consecutive fragments ~23 degrees apart) or ``"path"`` (a hand-held scan: a smooth walk through
        the free floor space with a slowly turning view, :func:`~gmonet_jax.data.synthetic.path.scan_path`).
      path_step_m: ``"path"`` only: the most the camera travels between consecutive fragments (m); the walking
        speed varies smoothly between 40 % and 100 % of it.
      path_step_deg: ``"path"`` only: the largest rotation between consecutive fragments (degrees); three
        quarters of it is the heading's turn rate limit, a quarter the pitch / roll jitter's.
      path_clearance: ``"path"`` only: the camera stays at least this far (m, horizontally) from walls and from
        anything standing on the floor (less in a room without that much free space: see ``scan_path``).
      scene_style: ``"classic"`` (the original four layouts, rectangular rooms) or ``"varied"`` (L-shaped rooms,
        columns and wall bump-outs, windows, wall shelves, six layouts, more furniture types with randomised
        shapes - L-shaped sofas and desks, round tables, stools, beds, plants, monitors - and denser clutter,
        round a walkway kept clear for the ``"path"`` camera; the ``"loop"`` camera knows nothing of furniture and
        may pass through the columns and tall pieces of a varied room).

    The defaults of the last five fields are the original generator's; :meth:`to_dict` leaves a field at its
    default out, so a dataset made with the original settings keeps its original ``synthetic_info.json``.
    """

    seed: int = 0
    train_scenes: int = 10
    val_scenes: int = 2
    test_scenes: int = 4
    fragments_per_scene: int = 20
    frames_per_fragment: int = 5
    image_width: int = 160
    image_height: int = 120
    fov_deg: float = 57.0
    min_range: float = 0.4
    max_range: float = 4.0
    noise_sigma0: float = 0.001
    noise_sigma_quad: float = 0.0008
    noise_correlated: float = 1.5
    grazing_start_deg: float = 65.0
    grazing_stop_deg: float = 85.0
    dropout: float = 0.02
    dark_object_prob: float = 0.1
    dark_dropout: float = 0.7
    voxel_size: float = 0.025
    overlap_radius: float = 0.0375
    high_band: tuple[float, float] = (0.3, 1.0)
    low_band: tuple[float, float] = (0.1, 0.3)
    max_pairs_per_band: int = 40
    room_size: tuple[float, float] = (3.0, 8.0)
    loops: float = 1.3
    fragment_sweep: float = 2.0
    trajectory: str = "loop"
    path_step_m: float = 0.3
    path_step_deg: float = 8.0
    path_clearance: float = 0.5
    scene_style: str = "classic"

    def __post_init__(self):
        for name in ("high_band", "low_band", "room_size"):  # a JSON list (an info file's config) -> tuple
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))

        def _int(name, minimum):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):  # numpy integers too
                raise TypeError(f"SyntheticConfig.{name} must be an int, got {type(v).__name__} {v!r}")
            if v < minimum:
                raise ValueError(f"SyntheticConfig.{name} must be >= {minimum}, got {v}")

        for name in ("train_scenes", "val_scenes", "test_scenes", "max_pairs_per_band"):
            _int(name, 0)
        _int("fragments_per_scene", 2)
        _int("frames_per_fragment", 1)
        _int("image_width", 8)
        _int("image_height", 8)
        _int("seed", 0)
        if self.train_scenes + self.val_scenes + self.test_scenes == 0:
            raise ValueError("SyntheticConfig: train_scenes + val_scenes + test_scenes must be >= 1, got 0")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"SyntheticConfig.fov_deg must be in [10, 150], got {self.fov_deg}")
        if not 0.0 < self.min_range < self.max_range:
            raise ValueError(f"SyntheticConfig: need 0 < min_range < max_range, got min_range={self.min_range}, "
                             f"max_range={self.max_range}")
        for name in ("noise_sigma0", "noise_sigma_quad", "noise_correlated"):
            if getattr(self, name) < 0:
                raise ValueError(f"SyntheticConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dropout", "dark_object_prob", "dark_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"SyntheticConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.grazing_start_deg < self.grazing_stop_deg <= 90.0:
            raise ValueError("SyntheticConfig: need 0 <= grazing_start_deg < grazing_stop_deg <= 90, got "
                             f"{self.grazing_start_deg}, {self.grazing_stop_deg}")
        for name in ("voxel_size", "overlap_radius", "loops", "fragment_sweep"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SyntheticConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("high_band", "low_band"):
            band = getattr(self, name)
            if len(band) != 2 or not 0.0 <= band[0] < band[1] <= 1.0:
                raise ValueError(f"SyntheticConfig.{name} must be (lo, hi) with 0 <= lo < hi <= 1, got {band}")
        if self.low_band[1] > self.high_band[0]:
            raise ValueError(f"SyntheticConfig: low_band {self.low_band} and high_band {self.high_band} overlap "
                             "(low_band[1] must be <= high_band[0])")
        lo, hi = self.room_size
        if not 2.5 <= lo <= hi <= 20.0:
            raise ValueError(f"SyntheticConfig.room_size must be (lo, hi) with 2.5 <= lo <= hi <= 20, got "
                             f"{self.room_size}")
        for name, choices in (("trajectory", TRAJECTORIES), ("scene_style", SCENE_STYLES)):
            if getattr(self, name) not in choices:
                raise ValueError(f"SyntheticConfig.{name} must be one of {choices}, got {getattr(self, name)!r}")
        for name, lo, hi in (("path_step_m", 0.01, 2.0), ("path_step_deg", 0.1, 90.0), ("path_clearance", 0.1, 1.5)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not lo <= v <= hi:
                raise ValueError(f"SyntheticConfig.{name} must be a number in [{lo}, {hi}], got {v!r}")

    @property
    def version(self) -> str:
        """:data:`SYNTHETIC_VERSION` ("v1") with the original trajectory and rooms, else
        :data:`SYNTHETIC_VERSION_V2`; written to ``synthetic_info.json`` and into the default cache folder name."""
        legacy = self.trajectory == "loop" and self.scene_style == "classic"
        return SYNTHETIC_VERSION if legacy else SYNTHETIC_VERSION_V2

    def replace(self, **changes) -> SyntheticConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values, without the later options (:data:`_LATER_FIELDS`) left at their defaults:
        a dataset of the original settings records exactly the original config; ``SyntheticConfig(**d)`` inverts
        it."""
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        return {k: v for k, v in out.items() if not (k in _LATER_FIELDS and v == _FIELD_DEFAULTS[k])}


_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SyntheticConfig)}
_LATER_FIELDS = ("trajectory", "path_step_m", "path_step_deg", "path_clearance", "scene_style")


DEFAULT_CONFIG = SyntheticConfig()

WORLD_CONFIG = DEFAULT_CONFIG.replace(train_scenes=150, val_scenes=10, test_scenes=8, fragments_per_scene=30,
                                      trajectory="path", scene_style="varied")
"""A big training world: 168 "varied" rooms (six layouts cycling with the scene index) scanned along a hand-held
path (at most 0.3 m and 8 degrees between consecutive fragments), 30 fragments per room (a walk of ~6 m, so the
path comes back on itself now and then), up to 40 pairs per room and band."""

DEMO_CONFIG = WORLD_CONFIG.replace(train_scenes=30, val_scenes=4, test_scenes=4)
"""The main command's world (the ``cpu_demo`` preset): :data:`WORLD_CONFIG`'s rooms, camera path and pairs on 38
rooms (30 / 4 / 4), small enough to generate in a few minutes of a 2-core machine. On it the demo's coarse level
learns in its 300 steps; on the original generator's 10 box rooms it stays near chance (docs/training.md)."""

#: The named synthetic datasets (``DataConfig.synthetic_world``, ``make_synthetic --preset``).
WORLDS = {"default": DEFAULT_CONFIG, "demo": DEMO_CONFIG, "world": WORLD_CONFIG}


# ---------------------------------------------------------------------------------------------------------
# The outdoor LiDAR dataset (gmonet_jax.data.synthetic.lidar)
# ---------------------------------------------------------------------------------------------------------

_KITTI_SEQUENCES = {"train": range(0, 6), "val": range(6, 8), "test": range(8, 11)}


@dataclass(frozen=True)
class LidarConfig(Replaceable):
    """Spinning multi-beam LiDAR (defaults: Velodyne HDL-64E as on the KITTI car). Angles in degrees, lengths in m.

    Attributes:
      num_beams: lasers (rings), at evenly spaced elevations from elevation_max_deg down to elevation_min_deg.
      azimuth_resolution_deg: horizontal step between firings (HDL-64E at 10 Hz: ~0.17); 0.2-0.4 gives
        ~30-90k returns per street scan.
      min_range, max_range: returns outside are dropped (the ego car body; the sensor's reach).
      range_noise: sigma of the Gaussian range noise along the ray (HDL-64E: ~2 cm).
      dropout: probability that a return is lost at random.
      sensor_height: height of the sensor above the ground (KITTI: 1.73 m).
    """

    num_beams: int = 64
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.8
    azimuth_resolution_deg: float = 0.3
    min_range: float = 2.5
    max_range: float = 80.0
    range_noise: float = 0.02
    dropout: float = 0.03
    sensor_height: float = 1.73

    def __post_init__(self):
        if self.num_beams < 1:
            raise ValueError(f"LidarConfig.num_beams must be >= 1, got {self.num_beams}")
        if not 0 < self.azimuth_resolution_deg <= 90:
            raise ValueError(f"LidarConfig.azimuth_resolution_deg must be in (0, 90], got "
                             f"{self.azimuth_resolution_deg}")
        if not self.elevation_min_deg < self.elevation_max_deg:
            raise ValueError(f"LidarConfig: elevation_min_deg ({self.elevation_min_deg}) must be below "
                             f"elevation_max_deg ({self.elevation_max_deg})")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"LidarConfig: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"LidarConfig.dropout must be in [0, 1), got {self.dropout}")


@dataclass(frozen=True)
class SyntheticLidarConfig(Replaceable):
    """What to generate (lengths in m).

    Attributes:
      seed: master seed; the same seed gives byte-identical files.
      train_sequences, val_sequences, test_sequences: KITTI sequence numbers per split (train 0-5, val 6-7,
        test 8-10, so the split of a sequence number is the benchmark's).
      sequence_length: metres driven per sequence (a standard pair spans ~10 m of driving).
      frame_spacing: metres between consecutive frames (KITTI: 10 Hz at ~36 km/h = 1 m).
      road_half_width: kerb-to-centre distance; the sensor drives at -lane_offset (right lane).
      write_all_frames: also write the scans that are in no standard pair.
      lidar: the sensor.
    """

    seed: int = 0
    train_sequences: tuple[int, ...] = (0, 1)
    val_sequences: tuple[int, ...] = (6,)
    test_sequences: tuple[int, ...] = (8,)
    sequence_length: float = 250.0
    frame_spacing: float = 1.0
    road_half_width: float = 5.0
    lane_offset: float = 1.8
    write_all_frames: bool = False
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def __post_init__(self):
        seen: dict[int, str] = {}
        for split in SPLITS:
            for s in getattr(self, f"{split}_sequences"):
                if s not in _KITTI_SEQUENCES[split]:
                    raise ValueError(f"SyntheticLidarConfig.{split}_sequences: {s} is not a KITTI {split} sequence "
                                     f"({list(_KITTI_SEQUENCES[split])})")
                if s in seen:
                    raise ValueError(f"sequence {s} is listed in both {seen[s]} and {split}")
                seen[s] = split
        if self.sequence_length < 12 * self.frame_spacing or self.frame_spacing <= 0:
            raise ValueError(f"SyntheticLidarConfig: sequence_length ({self.sequence_length}) must cover at least "
                             f"one 10 m pair at frame_spacing {self.frame_spacing} > 0")

    def splits(self) -> dict[str, tuple[int, ...]]:
        return {s: tuple(getattr(self, f"{s}_sequences")) for s in SPLITS}


DEFAULT_LIDAR_CONFIG = SyntheticLidarConfig()
