"""Loop closure: place-recognition candidates verified by registration, then a pose graph.

A new keyframe is compared (``skd_ros.mapping.place``) with every keyframe at least
``min_gap_keyframes`` older (the newer ones are the odometry's neighbours, not loops); the
``candidates`` best are registered against it with the odometry's matching and a strict
acceptance rule, a loop must not move the keyframe farther than the odometry can have drifted
since the last loop (``drift_allowed``: repeated structure registers well, but elsewhere), and
the one with the most distinct inliers is the loop, its transform refined by ICP of the
source's keypoints against the target's and its ``refine_neighbours`` neighbours' on each
side. Accepted loops and the odometry between consecutive keyframes go into Open3D's
pose-graph optimisation
(Levenberg-Marquardt with a line process that can still prune a loop that disagrees with the
rest: a second guard against a false one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from skd_ros.mapping.keyframes import Keyframe
from skd_ros.mapping.place import PlaceIndex
from skd_ros.registration import (
    SOLVERS,
    AcceptanceConfig,
    RansacConfig,
    accept,
    pose_errors,
    refine_icp,
    register,
    transform_points,
)

EDGE_MATCH_DISTANCE_M = 1.0  # keypoint pairs this close under an edge's transform weigh it
REFINE_DISTANCE_M = 0.5  # ICP correspondences of keypoints against several keyframes' keypoints


@dataclass(frozen=True)
class LoopConfig:
    """Candidates per keyframe and the acceptance a loop must pass (stricter than odometry's)."""

    candidates: int = 5
    min_gap_keyframes: int = 10
    solver: str = 'kiss_matcher'
    min_inliers: int = 30
    min_inlier_ratio: float = 0.05
    min_keypoint_overlap: float = 0.3
    drift_ratio: float = 0.1
    min_drift_m: float = 2.0
    drift_deg_per_m: float = 0.1
    min_drift_deg: float = 5.0
    refine_neighbours: int = 2

    @property
    def acceptance(self) -> AcceptanceConfig:
        """The acceptance rule of a loop (keypoints only: a map keeps no clouds)."""
        return AcceptanceConfig(
            self.min_inliers, self.min_inlier_ratio, self.min_keypoint_overlap, 0.0
        )

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        self.acceptance.validate()
        if self.candidates < 1 or self.min_gap_keyframes < 1 or self.refine_neighbours < 0:
            raise ValueError('LoopConfig: candidates, min_gap_keyframes >= 1, '
                             'refine_neighbours >= 0')  # fmt: skip
        if self.solver not in SOLVERS:
            raise ValueError(f'LoopConfig.solver={self.solver!r}: must be one of {SOLVERS}')
        drift = (self.drift_ratio, self.min_drift_m, self.drift_deg_per_m, self.min_drift_deg)
        if min(drift) < 0:
            raise ValueError(f'LoopConfig: the drift bounds must be >= 0, got {drift}')

    def drift_allowed(self, path_m: float) -> tuple[float, float]:
        """How far (m, deg) a loop may move a keyframe after ``path_m`` metres without one."""
        return (
            max(self.min_drift_m, self.drift_ratio * path_m),
            max(self.min_drift_deg, self.drift_deg_per_m * path_m),
        )


@dataclass(frozen=True)
class Loop:
    """An accepted loop: keyframe ``source`` seen again at the older ``target``.

    ``transform``: T_target_source, as registered. ``inliers``: its distinct inliers.
    """

    source: int
    target: int
    transform: np.ndarray
    inliers: int
    place_score: float


def verify(
    source: Keyframe,
    target: Keyframe,
    config: LoopConfig,
    ransac: RansacConfig,
) -> tuple[np.ndarray | None, int]:
    """Register ``source`` onto ``target``: (T_target_source or None when refused, inliers)."""
    result = register(
        source.xyz, source.descriptor, target.xyz, target.descriptor, ransac, False, config.solver
    )
    ok, _ = accept(result, source.xyz, target.xyz, config.acceptance)
    return (result.transform if ok else None), int(result.distinct_inliers or 0)


class LoopDetector:
    """Finds the loop of each new keyframe against the older ones (module docstring)."""

    def __init__(self, config: LoopConfig, place: PlaceIndex, ransac: RansacConfig) -> None:
        config.validate()
        self.config, self.place, self.ransac = config, place, ransac

    def add(
        self,
        keyframes: list[Keyframe],
        index: int,
        admissible: Callable[[int, np.ndarray], bool] | None = None,
    ) -> Loop | None:
        """Index ``keyframes[index]`` (the newest) and return its verified loop, if any.

        ``admissible(target, T_target_source)``: whether a verified loop is plausible (the
        mapper's drift bound); None admits every one.
        """
        keyframe = keyframes[index]
        vector = self.place.describe(keyframe.xyz, keyframe.descriptor)
        allowed = np.arange(len(self.place)) <= index - self.config.min_gap_keyframes
        candidates = self.place.query(vector, self.config.candidates, allowed)
        self.place.add(vector)
        best = None
        for target, score in candidates:
            transform, inliers = verify(keyframe, keyframes[target], self.config, self.ransac)
            if transform is None or (admissible and not admissible(target, transform)):
                continue
            if best is None or inliers > best.inliers:
                best = Loop(index, target, transform, inliers, score)
        if best is not None and self.config.refine_neighbours > 0:
            best = replace(best, transform=self._refine(keyframes, best))
        return best

    def _refine(self, keyframes: list[Keyframe], loop: Loop) -> np.ndarray:
        """ICP of the source's keypoints on the target's and its neighbours' (target frame)."""
        n = self.config.refine_neighbours
        target = keyframes[loop.target]
        world_to_target = np.linalg.inv(target.pose)
        near = keyframes[max(loop.target - n, 0) : loop.target + n + 1]
        points = [transform_points(k.xyz, world_to_target @ k.pose) for k in near]
        return refine_on_keypoints(keyframes[loop.source].xyz, np.concatenate(points),
                                   loop.transform, REFINE_DISTANCE_M)  # fmt: skip


def refine_on_keypoints(
    xyz: np.ndarray, target: np.ndarray, initial: np.ndarray, distance_m: float
) -> np.ndarray:
    """Refine ``initial`` (xyz -> target) by point-to-point ICP on keypoints (<= distance_m)."""
    icp = refine_icp(xyz, target, initial, distance_m, method='point_to_point')
    return icp.transform


def edge_information(source: Keyframe, target: Keyframe, transform: np.ndarray) -> np.ndarray:
    """Open3D's 6x6 information of an edge from the keypoint pairs it aligns (within 1 m)."""
    src, tgt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points = o3d.utility.Vector3dVector(source.xyz.astype(np.float64))
    tgt.points = o3d.utility.Vector3dVector(target.xyz.astype(np.float64))
    return o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        src, tgt, EDGE_MATCH_DISTANCE_M, transform
    )


@dataclass(frozen=True)
class Edge:
    """A pose-graph constraint: ``transform`` = T_target_source, its 6x6 ``information``."""

    source: int
    target: int
    transform: np.ndarray
    information: np.ndarray
    uncertain: bool


def odometry_edge(keyframes: list[Keyframe], odometry: list[np.ndarray], i: int) -> Edge:
    """Return the certain edge from keyframe ``i`` to ``i + 1`` by their odometry poses."""
    transform = np.linalg.inv(odometry[i + 1]) @ odometry[i]
    info = edge_information(keyframes[i], keyframes[i + 1], transform)
    return Edge(i, i + 1, transform, info, uncertain=False)


def loop_edge(keyframes: list[Keyframe], loop: Loop) -> Edge:
    """Return the uncertain edge of an accepted loop (the line process may prune it)."""
    info = edge_information(keyframes[loop.source], keyframes[loop.target], loop.transform)
    return Edge(loop.source, loop.target, loop.transform, info, uncertain=True)


def optimise_pose_graph(initial: np.ndarray, edges: list[Edge]) -> np.ndarray:
    """Optimised T_map_keyframe (N, 4, 4) from ``initial`` poses and ``edges``; node 0 fixed."""
    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for pose in initial:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(pose, dtype=np.float64)))
    for e in edges:
        graph.edges.append(
            reg.PoseGraphEdge(e.source, e.target, e.transform, e.information, e.uncertain)
        )
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=EDGE_MATCH_DISTANCE_M,
        edge_prune_threshold=0.25,
        preference_loop_closure=1.0,
        reference_node=0,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            graph,
            reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            option,
        )
    return np.array([node.pose for node in graph.nodes])


LOOP_RADIUS_M = 5.0  # a keyframe has a loop to find when an older one lay this close (truth)
WRONG_M, WRONG_DEG = 1.0, 5.0  # an accepted loop is wrong when it errs by more than these


def loop_metrics(loops: list[Loop], truth: np.ndarray, min_gap_keyframes: int) -> dict:
    """Precision and recall of ``loops`` against the keyframes' true poses ``truth`` (N, 4, 4).

    A loop is right when its transform is within 1 m / 5 deg of the true one; recall counts
    the keyframes with an older one (``min_gap_keyframes`` back or more) within 5 m that got a
    right loop.
    """
    wrong = 0
    for loop in loops:
        error = pose_errors(loop.transform, np.linalg.inv(truth[loop.target]) @ truth[loop.source])
        wrong += bool(error.rte_m > WRONG_M or error.rre_deg > WRONG_DEG)
    xyz = truth[:, :3, 3]
    distance = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1)
    chances = {
        i for i in range(len(xyz))
        if (distance[i, : max(i - min_gap_keyframes + 1, 0)] < LOOP_RADIUS_M).any()
    }  # fmt: skip
    found = {loop.source for loop in loops}
    return {
        'loops': len(loops),
        'wrong': wrong,
        'precision': (len(loops) - wrong) / len(loops) if loops else None,
        'chances': len(chances),
        'recall': len(found & chances) / len(chances) if chances else None,
    }
