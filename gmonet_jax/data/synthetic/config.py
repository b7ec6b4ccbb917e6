"""What the synthetic indoor benchmark generates (:class:`SyntheticConfig`) and the names of its on-disk layout."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

SYNTHETIC_VERSION = "v1"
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

    def __post_init__(self):
        def _int(name, minimum):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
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

    def replace(self, **changes) -> SyntheticConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


DEFAULT_CONFIG = SyntheticConfig()
