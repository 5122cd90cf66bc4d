"""The keypoint pipeline: points -> preprocess -> detector -> 3DFeat-Net descriptors -> Keypoints.

This is the one place where a scan enters and keypoints leave. Stages (``Pipeline.run``):
1. preprocess: drop non-finite rows, crop to ``[min_range, max_range]`` (3-D distance from the
   sensor), grid-average on a ``voxel_size`` grid (3DFeat-Net's test preprocessing), then keep a
   seeded random subset of at most ``max_points``;
2. detect: the configured detector chooses keypoints in the preprocessed cloud;
3. describe: the descriptor network (a 3DFeat-Net: ``descriptor_weights``, by default the
   detectors' ``featnet_weights``) regresses the orientation at each keypoint from the points
   of its 2 m ball it was trained with (64), then describes each keypoint once per ball radius
   of ``describe_radii`` from ``describe_samples`` points of that ball (a larger ball seen as a
   coarser copy of the trained one: the context that still matches from 5-30 m away), and
   concatenates the 32-D parts into one L2-normalised descriptor, whatever the detector.
   Detectors that score with a 3DFeat-Net
   (``skd``'s saliency, ``featnet``'s attention) keep ``featnet_weights``, the network they were
   trained for: another descriptor network needs no detector retrained.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skd_ros.detectors import available_detectors, make_detector
from skd_ros.memory import keep_freed_memory
from skd_ros.nn.featnet import DEFAULT_WEIGHTS, PRECISIONS, FeatNet
from skd_ros.nn.featnet_infer import infer
from skd_ros.nn.ops import crop, voxel_downsample

WEIGHTS_FIELDS = ('featnet_weights', 'descriptor_weights', 'skd_weights', 'skd_fast_weights')
MAX_DESCRIBE_RADII = 4
MAX_DESCRIBE_RADIUS_M = 20.0


class ConfigError(ValueError):
    """A pipeline parameter is missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class PipelineConfig:
    """Every knob of the pipeline; ``validate()`` is the one place that checks them."""

    detector: str = 'skd_fast'  # the distilled student; 'skd' is the paper's method
    num_keypoints: int = 512
    score_threshold: float = 0.0  # absolute floor on the detector score
    nms_radius: float = 0.5  # m; 0 disables NMS (detectors that use it)
    nms_cell: float = 0.5  # m; skd_fast keeps the best point per grid cell of this size; 0: off
    # skd_fast: points whose 1 m neighbourhood is flatter than this vertical share come last
    min_vertical_share: float = 0.15  # validation: more wide pairs; 0: off
    voxel_size: float = 0.2  # m; 0 disables the voxel grid
    min_range: float = 0.0  # m
    max_range: float = 80.0  # m; HDL-64E returns end near 80 m on KITTI
    max_points: int = 32_768  # cap after voxelisation (a KITTI scan has ~32k voxels)
    num_candidates: int = 4096  # points scored by attention/saliency (SKD is trained at 4096)
    describe_samples: int = 128  # points per ball per descriptor (orientation: the trained 64)
    describe_radii: tuple[float, ...] = (2.0, 4.0)  # m; one 32-D part per ball radius
    device: str = 'cpu'
    precision: str = 'auto'  # detection branch: auto (bf16 where native), fp32, bf16
    featnet_weights: str | None = None  # None: the shipped skd_ros/weights/featnet.pt
    descriptor_weights: str | None = None  # the output descriptors' network; None: featnet's
    skd_weights: str | None = None  # None: the shipped skd_ros/weights/skd.pt (skd detectors)
    skd_fast_weights: str | None = None  # None: the shipped skd_ros/weights/skd_fast.pt
    seed: int = 0

    def validate(self) -> PipelineConfig:
        """Raise ``ConfigError`` naming the field, its value and the allowed range."""
        detectors = available_detectors()
        if self.detector not in detectors:
            _fail('detector', self.detector, f'one of {detectors}')
        for name in ('num_keypoints', 'max_points', 'num_candidates', 'describe_samples'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                _fail(name, value, 'an integer >= 1')
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            _fail('seed', self.seed, 'an integer >= 0')
        for name in (
            'score_threshold',
            'nms_radius',
            'nms_cell',
            'min_vertical_share',
            'voxel_size',
            'min_range',
            'max_range',
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                _fail(name, value, 'a number')
            if name != 'score_threshold' and not 0 <= value < float('inf'):
                _fail(name, value, 'a finite number >= 0')
        if self.min_vertical_share > 1:
            _fail('min_vertical_share', self.min_vertical_share, 'a number in [0, 1]')
        radii = self.describe_radii
        if (
            not isinstance(radii, tuple)
            or not 1 <= len(radii) <= MAX_DESCRIBE_RADII
            or len(set(radii)) != len(radii)
            or not all(_is_number(r) and 0 < r <= MAX_DESCRIBE_RADIUS_M for r in radii)
        ):
            _fail(
                'describe_radii',
                radii,
                f'a tuple of 1-{MAX_DESCRIBE_RADII} distinct radii in '
                f'(0, {MAX_DESCRIBE_RADIUS_M}] m',
            )
        if not self.max_range > self.min_range:
            _fail('max_range', self.max_range, f'> min_range ({self.min_range})')
        if self.device != 'cpu' and not self.device.startswith('cuda'):
            _fail('device', self.device, "'cpu', 'cuda' or 'cuda:N'")
        if self.device.startswith('cuda') and not torch.cuda.is_available():
            _fail('device', self.device, "'cpu' (CUDA is not available here)")
        if self.precision not in PRECISIONS:
            _fail('precision', self.precision, f'one of {PRECISIONS}')
        for name in WEIGHTS_FIELDS:
            value = getattr(self, name)
            if value is not None and not Path(value).is_file():
                _fail(name, value, 'an existing weights file or None')
        return self

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PipelineConfig:
        """Build and validate from a YAML/ROS-parameter dict; unknown keys are an error.

        An empty string for a ``WEIGHTS_FIELDS`` field means the shipped weights (ROS
        parameters cannot be None). Integers given for float fields are accepted, and any
        sequence (a YAML list, a ROS double array) for ``describe_radii``.
        """
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfigError(f'unknown pipeline parameter(s) {unknown}; known: {sorted(known)}')
        values = dict(values)
        for name in WEIGHTS_FIELDS:
            if values.get(name) == '':
                values[name] = None
        radii = values.get('describe_radii')
        if isinstance(radii, Sequence) and not isinstance(radii, str):
            values['describe_radii'] = tuple(float(r) if _is_number(r) else r for r in radii)
        for name, value in values.items():
            if (
                known[name].type == 'float'
                and isinstance(value, int)
                and not isinstance(value, bool)
            ):
                values[name] = float(value)
        return cls(**values).validate()


@dataclass
class Keypoints:
    """Pipeline output for one scan.

    ``xyz`` (K,3) float32: keypoint positions (voxel averages, where the descriptor was
    computed); ``score`` (K,) float32, descending; ``descriptor`` (K,D) float32, L2-normalised
    (D: 32 per radius of ``describe_radii``); ``index`` (K,) int64: the input row nearest each
    keypoint's voxel average; ``timings_ms``: preprocess, detect, describe.
    """

    xyz: np.ndarray
    score: np.ndarray
    descriptor: np.ndarray
    index: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.index.shape[0])


class Pipeline:
    """Load the networks once, then turn point clouds into keypoints with descriptors."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = (config or PipelineConfig()).validate()
        keep_freed_memory()  # a scan's temporaries reuse the last scan's memory
        weights = Path(self.config.featnet_weights or DEFAULT_WEIGHTS)
        self.model = FeatNet.load(weights, device=self.config.device)
        self.detector = make_detector(self.config.detector, self.config)
        self.describer = self.model
        describer = Path(self.config.descriptor_weights or weights)
        if describer.resolve() != weights.resolve():
            self.describer = FeatNet.load(describer, device=self.config.device)
        self.descriptor_weights = describer  # the file whose network describes
        self.descriptor_dim = self.describer.config.descriptor_dim * len(
            self.config.describe_radii
        )
        # a detector's orientations are reused when its network describes (the detection branch
        # takes the trained samples and ball whatever we describe), its descriptors only if also
        # sampled as ours would be
        self._reuse_orientations = self.describer is self.model
        self._reuse_descriptors = (
            self._reuse_orientations
            and self.config.describe_samples == self.model.config.num_samples
            and self.config.describe_radii == (self.model.config.radius,)
        )

    def preprocess(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the cloud the detector sees (M,3) float32 and each point's input row (M,)."""
        xyz = np.asarray(points)
        if xyz.ndim != 2 or xyz.shape[1] < 3:
            raise ValueError(f'points must be an (N, >=3) array, got shape {xyz.shape}')
        xyz = xyz[:, :3].astype(np.float32, copy=False)
        rows = crop(xyz, self.config.min_range, self.config.max_range)
        if len(rows) and self.config.voxel_size > 0:
            cloud, rows = voxel_downsample(xyz, self.config.voxel_size, rows)
        else:
            cloud = np.ascontiguousarray(xyz[rows])
        if len(rows) > self.config.max_points:
            rng = np.random.default_rng(self.config.seed)
            keep = np.sort(rng.choice(len(rows), self.config.max_points, replace=False))
            cloud, rows = cloud[keep], rows[keep]
        return cloud.astype(np.float32, copy=False), rows.astype(np.int64)

    def run(self, points: np.ndarray, num_keypoints: int | None = None) -> Keypoints:
        """Detect and describe keypoints in ``points`` (N,>=3); ``num_keypoints`` overrides K."""
        start = time.perf_counter()
        cloud, rows = self.preprocess(points)
        return self.run_preprocessed(cloud, rows, num_keypoints, _ms_since(start))

    def run_preprocessed(
        self,
        cloud: np.ndarray,
        rows: np.ndarray,
        num_keypoints: int | None = None,
        preprocess_ms: float = 0.0,
    ) -> Keypoints:
        """Run stages 2 and 3 on the output of ``preprocess`` (callers that need the cloud too)."""
        k = self.config.num_keypoints if num_keypoints is None else num_keypoints
        start = time.perf_counter()
        cloud = np.ascontiguousarray(cloud, dtype=np.float32).reshape(-1, 3)
        rows = np.asarray(rows, dtype=np.int64)
        tensor = torch.from_numpy(cloud).to(self.config.device)
        timings = {'preprocess': preprocess_ms + _ms_since(start)}

        start = time.perf_counter()
        with torch.inference_mode():
            selection = self.detector.select(tensor, self.model, k)
        index = selection.index
        timings['detect'] = _ms_since(start)

        start = time.perf_counter()
        if selection.descriptor is not None and self._reuse_descriptors:
            descriptor = selection.descriptor.float().cpu().numpy()
        else:
            orientation = selection.orientation if self._reuse_orientations else None
            descriptor = self._describe(tensor, tensor[index], orientation)
        timings['describe'] = _ms_since(start)
        index = index.cpu().numpy()
        return Keypoints(
            xyz=cloud[index],
            score=selection.score.cpu().numpy().astype(np.float32),
            descriptor=descriptor,
            index=rows[index],
            timings_ms=timings,
        )

    def describe_at(self, points: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """Descriptors (K,D) float32 at arbitrary positions ``xyz`` (K,3) of the cloud ``points``.

        The cloud is preprocessed as in ``run``; orientation is regressed at each position.
        For detectors that live outside the pipeline (e.g. Open3D ISS baselines).
        """
        cloud, _ = self.preprocess(points)
        device = self.config.device
        centers = torch.from_numpy(np.asarray(xyz, dtype=np.float32).reshape(-1, 3)).to(device)
        return self._describe(torch.from_numpy(cloud).to(device), centers)

    def _describe(
        self, cloud: torch.Tensor, centers: torch.Tensor, orientation: torch.Tensor | None = None
    ) -> np.ndarray:
        """Descriptors at ``centers``; ``orientation`` (K,2): the regressed one, if known.

        The orientation comes from the trained ball; each radius of ``describe_radii`` adds
        its unit 32-D part, and the concatenation is scaled back to unit length.
        """
        if centers.shape[0] == 0 or cloud.shape[0] == 0:
            return np.zeros((centers.shape[0], self.descriptor_dim), dtype=np.float32)
        radii, trained = self.config.describe_radii, self.describer.config.radius
        describe = partial(
            infer,
            self.describer,
            cloud,
            centers,
            dtype=self.detector.dtype,
            num_samples=self.config.describe_samples,
        )
        parts = {}
        with torch.inference_mode():
            if orientation is None:  # regressed in the trained ball, with its part if we use it
                out = describe(radius=trained, describe=trained in radii)
                orientation = out['orientation']
                if trained in radii:
                    parts[trained] = out['descriptor']
            for radius in radii:
                if radius not in parts:
                    parts[radius] = describe(orientation=orientation, radius=radius)['descriptor']
            descriptor = torch.cat([parts[r] for r in radii], dim=1) / len(radii) ** 0.5
        return descriptor.float().cpu().numpy()


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ConfigError(f'PipelineConfig.{name}={value!r}: must be {allowed}')


def _ms_since(start: float) -> float:
    if torch.cuda.is_initialized():
        torch.cuda.synchronize()  # honest stage timings on the GPU
    return (time.perf_counter() - start) * 1e3
