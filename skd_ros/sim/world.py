"""Procedural worlds: street grids on gently sloped terrain, and scenes beyond streets.

A street world ('urban', 'suburban', 'sparse') is a grid of roads (axis-aligned, varied block
sizes) with raised sidewalks behind kerbs; each block is filled by kind (perimeter buildings
with facade detail, detached houses with gardens, parks, parking lots, open lots, forest), and
the streets carry parked cars, street lights, signs and trees. The scenes ('indoor',
'construction', 'forest'; their blocks are in `skd_ros.sim.scenes`) use the same grid as
corridors between rooms and halls, aisles between a building site's blocks, or trails through
woods. Everything is one triangle mesh with a semantic label and an albedo per triangle. The
same `WorldConfig` always gives the same mesh.

Driving (or walking) happens on the inner roads (not the outermost ring), so the sensor always
sees a block's worth of scenery beyond the route.
"""

import functools
from dataclasses import dataclass

import numpy as np

from skd_ros.sim.config import WorldConfig
from skd_ros.sim.mesh import Label, Mesh, MeshBuilder
from skd_ros.sim.scenes import SceneBlocks

_LANE_OFFSET_M = 1.75  # the ego vehicle drives on the right-hand lane's centre line


@dataclass(frozen=True)
class _Style:
    """Numbers that make a world urban, suburban, sparse, indoor, construction or forest.

    block_kinds: probability of each block kind (`_block_<kind>` fills a block). scene: which
    `_finish_<scene>` adds what spans blocks (street furniture, ceilings, a site fence, ...).
    floor: (label, albedo) of all ground, or None for road / sidewalk / terrain. The terrain
    is a sum of n_waves sines of wavelengths in wavelength_m and total amplitude up to
    slope_amplitude_m. turn_radius_m: (left, right) corner radius ranges of a route.
    """

    n_blocks: int
    block_m: tuple[float, float]
    road_half_width_m: float
    slope_amplitude_m: float
    block_kinds: dict[str, float]
    cruise_speed_ms: tuple[float, float]
    sidewalk_m: float = 0.0
    kerb_m: float = 0.0
    building_height_m: tuple[float, float] = (3.0, 6.0)
    building_depth_m: tuple[float, float] = (8.0, 11.0)
    frontage_m: tuple[float, float] = (15.0, 25.0)
    street_tree_prob: float = 0.0
    light_spacing_m: float = 30.0
    parked_car_prob: float = 0.0
    scene: str = 'streets'
    floor: tuple[Label, float] | None = None
    n_waves: int = 3
    wavelength_m: tuple[float, float] = (200.0, 450.0)
    turn_radius_m: tuple[tuple[float, float], tuple[float, float]] = ((9.0, 14.0), (6.0, 9.0))
    lane_offset_m: float = _LANE_OFFSET_M
    margin_m: float = 100.0


_STYLES = {
    'urban': _Style(
        n_blocks=5,
        block_m=(60.0, 95.0),
        road_half_width_m=7.0,
        sidewalk_m=3.5,
        kerb_m=0.15,
        slope_amplitude_m=1.5,
        block_kinds={'buildings': 0.72, 'park': 0.1, 'parking': 0.1, 'open': 0.08},
        building_height_m=(8.0, 30.0),
        building_depth_m=(10.0, 18.0),
        frontage_m=(12.0, 30.0),
        street_tree_prob=0.6,
        light_spacing_m=30.0,
        parked_car_prob=0.75,
        cruise_speed_ms=(8.0, 12.0),
    ),
    'suburban': _Style(
        n_blocks=5,
        block_m=(80.0, 120.0),
        road_half_width_m=5.0,
        sidewalk_m=2.0,
        kerb_m=0.12,
        slope_amplitude_m=2.5,
        block_kinds={'houses': 0.7, 'park': 0.15, 'open': 0.15},
        building_height_m=(3.0, 6.0),
        building_depth_m=(8.0, 11.0),
        frontage_m=(15.0, 25.0),
        street_tree_prob=0.7,
        light_spacing_m=35.0,
        parked_car_prob=0.35,
        cruise_speed_ms=(9.0, 13.0),
    ),
    'sparse': _Style(
        n_blocks=4,
        block_m=(120.0, 180.0),
        road_half_width_m=3.5,
        sidewalk_m=0.0,
        kerb_m=0.0,
        slope_amplitude_m=3.0,
        block_kinds={'open': 0.45, 'houses': 0.25, 'forest': 0.3},
        building_height_m=(3.0, 6.0),
        building_depth_m=(8.0, 11.0),
        frontage_m=(20.0, 40.0),
        street_tree_prob=0.2,
        light_spacing_m=45.0,
        parked_car_prob=0.0,
        cruise_speed_ms=(12.0, 16.0),
    ),
    # A building floor: 2.8 m corridors between blocks of rooms (walls with doors, furniture)
    # and halls (pillars, racks, a high ceiling), ceilings everywhere, exterior walls.
    'indoor': _Style(
        n_blocks=6,
        block_m=(8.0, 16.0),
        road_half_width_m=1.4,
        slope_amplitude_m=0.0,
        block_kinds={'rooms': 0.7, 'hall': 0.3},
        cruise_speed_ms=(1.5, 3.0),
        scene='indoor',
        floor=(Label.FLOOR, 0.35),
        turn_radius_m=((0.8, 1.2), (0.8, 1.2)),
        lane_offset_m=0.3,
        margin_m=10.0,
    ),
    # A building site: 5 m aisles between concrete frames with scaffolding, material piles,
    # containers and cluttered yards, on uneven ground, inside a 2.4 m hoarding.
    'construction': _Style(
        n_blocks=5,
        block_m=(12.0, 18.0),
        road_half_width_m=2.5,
        slope_amplitude_m=0.4,
        block_kinds={'structure': 0.3, 'piles': 0.25, 'containers': 0.2, 'yard': 0.25},
        cruise_speed_ms=(2.0, 4.0),
        scene='construction',
        floor=(Label.TERRAIN, 0.3),
        n_waves=4,
        wavelength_m=(20.0, 60.0),
        turn_radius_m=((2.0, 3.0), (2.0, 3.0)),
        lane_offset_m=0.8,
        margin_m=30.0,
    ),
    # Woods on rolling ground cut by 2 m trails: tall trunks, crowns, undergrowth, fallen logs
    # and rocks; a few clearings; woods beyond the trail grid too.
    'forest': _Style(
        n_blocks=4,
        block_m=(30.0, 45.0),
        road_half_width_m=1.0,
        slope_amplitude_m=0.8,
        block_kinds={'woods': 0.8, 'clearing': 0.2},
        cruise_speed_ms=(1.5, 3.0),
        scene='forest',
        floor=(Label.TERRAIN, 0.35),
        n_waves=5,
        wavelength_m=(20.0, 80.0),
        turn_radius_m=((2.0, 4.0), (2.0, 4.0)),
        lane_offset_m=0.3,
        margin_m=40.0,
    ),
}


@dataclass(frozen=True)
class World:
    """A generated world.

    mesh: the triangle mesh. road_x: x of the roads running along y; road_y: y of the roads
    running along x (the driveable grid is road_x[1:-1] x road_y[1:-1]). lane_offset_m: lateral
    offset of the driving lane to the right of a road's centre line. cruise_speed_ms: range of
    vehicle cruise speeds on straights. turn_radius_m: (left, right) corner radius ranges of a
    route. terrain_waves: (K, 4) rows (amplitude, kx, ky, phase) of the
    terrain height sum(a * sin(kx x + ky y + phase)).
    """

    config: WorldConfig
    mesh: Mesh
    road_x: np.ndarray
    road_y: np.ndarray
    road_half_width_m: float
    lane_offset_m: float
    cruise_speed_ms: tuple[float, float]
    turn_radius_m: tuple[tuple[float, float], tuple[float, float]]
    terrain_waves: np.ndarray

    def terrain_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain (road surface) height at x, y."""
        return _terrain(self.terrain_waves, x, y)

    def terrain_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy) of the terrain at x, y."""
        a, kx, ky, ph = (w[:, None] for w in self.terrain_waves.T)
        arg = kx * np.ravel(x)[None] + ky * np.ravel(y)[None] + ph
        shape = np.shape(x)
        gx = (a * kx * np.cos(arg)).sum(0).reshape(shape)
        gy = (a * ky * np.cos(arg)).sum(0).reshape(shape)
        return gx, gy


def _terrain(waves: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    a, kx, ky, ph = (w[:, None] for w in waves.T)
    arg = kx * np.ravel(x)[None] + ky * np.ravel(y)[None] + ph
    return (a * np.sin(arg)).sum(0).reshape(np.shape(x))


@functools.lru_cache(maxsize=8)
def make_world(config: WorldConfig) -> World:
    """Generate the world described by `config` (deterministic in config.seed).

    The last few worlds are cached (they take about a second to build and are immutable: their
    arrays are read-only), so sequences and pair samplers on the same world share one.
    """
    world = _Generator(config).run()
    for array in (*vars(world.mesh).values(), world.road_x, world.road_y, world.terrain_waves):
        array.flags.writeable = False
    return world


class _Generator(SceneBlocks):
    """Builds one world: ground, blocks, what spans the blocks (`_finish_<scene>`), in order."""

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.style = _STYLES[config.style]
        self.rng = np.random.default_rng([config.seed, 0x5EED])
        self.mesh = MeshBuilder()
        st = self.style
        self.road_x = self._road_positions()
        self.road_y = self._road_positions()
        n_waves = st.n_waves
        wavelength = self.rng.uniform(*st.wavelength_m, n_waves)
        heading = self.rng.uniform(0.0, 2.0 * np.pi, n_waves)
        amplitude = (
            st.slope_amplitude_m * self.rng.uniform(0.0, 1.0) * self.rng.dirichlet([1.0] * n_waves)
        )
        k = 2.0 * np.pi / wavelength
        self.waves = np.stack(
            [
                amplitude,
                k * np.cos(heading),
                k * np.sin(heading),
                self.rng.uniform(0, 2 * np.pi, n_waves),
            ],
            axis=1,
        )
        # Boxes and other primitives are collected per label, then added in one batch each.
        self.boxes: dict[Label, list[tuple[np.ndarray, float]]] = {}

    def run(self) -> World:
        self._ground()
        hw, sw = self.style.road_half_width_m, self.style.sidewalk_m
        for i in range(len(self.road_x) - 1):
            for j in range(len(self.road_y) - 1):
                x0, x1 = self.road_x[i] + hw + sw, self.road_x[i + 1] - hw - sw
                y0, y1 = self.road_y[j] + hw + sw, self.road_y[j + 1] - hw - sw
                kinds = list(self.style.block_kinds)
                p = np.array([self.style.block_kinds[k] for k in kinds])
                kind = kinds[self.rng.choice(len(kinds), p=p / p.sum())]
                BLOCK_KINDS[kind](self, x0, x1, y0, y1)
        SCENE_FINISHERS[self.style.scene](self)
        for label, items in self.boxes.items():
            rows = np.array([r for r, _ in items])
            albedo = np.array([a for _, a in items])
            self.mesh.add_boxes(rows, label, albedo)
        return World(
            config=self.config,
            mesh=self.mesh.build(),
            road_x=self.road_x,
            road_y=self.road_y,
            road_half_width_m=hw,
            lane_offset_m=self.style.lane_offset_m,
            cruise_speed_ms=self.style.cruise_speed_ms,
            turn_radius_m=self.style.turn_radius_m,
            terrain_waves=self.waves,
        )

    # ---- helpers -------------------------------------------------------------------------

    def _road_positions(self) -> np.ndarray:
        sizes = self.rng.uniform(*self.style.block_m, self.style.n_blocks)
        pos = np.concatenate([[0.0], np.cumsum(sizes)])
        return pos - pos.mean()

    def _is_road(self, x: np.ndarray, y: np.ndarray, extra: float = 0.0) -> np.ndarray:
        hw = self.style.road_half_width_m + extra + 1e-9
        dx = np.abs(np.asarray(x)[..., None] - self.road_x).min(-1)
        dy = np.abs(np.asarray(y)[..., None] - self.road_y).min(-1)
        return (dx <= hw) | (dy <= hw)

    def surface(self, x, y) -> np.ndarray:
        """Ground height at x, y: the terrain, raised by the kerb height off the road."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        return _terrain(self.waves, x, y) + self.style.kerb_m * ~self._is_road(x, y)

    def box(self, label: Label, cx, cy, z0, z1, length, width, yaw=0.0, albedo=0.3) -> None:
        """Queue one box (see `MeshBuilder.add_boxes`)."""
        row = np.array([cx, cy, z0, z1, length, width, yaw], dtype=np.float64)
        self.boxes.setdefault(label, []).append((row, float(albedo)))

    def local_box(self, label, frame, a0, a1, b0, b1, z0, z1, albedo) -> None:
        """Queue a box given in a facade frame (origin, u, m): a along u, b along m."""
        origin, u, m = frame
        c = origin + u * (a0 + a1) / 2.0 + m * (b0 + b1) / 2.0
        yaw = np.arctan2(u[1], u[0])
        self.box(label, c[0], c[1], z0, z1, a1 - a0, b1 - b0, yaw, albedo)

    @staticmethod
    def _sides(x0, x1, y0, y1):
        """Return a block's four street edges: (origin, u along the edge, m inwards, length)."""
        return [
            (np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0),
            (np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0),
            (np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0),
            (np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), y1 - y0),
        ]

    # ---- ground --------------------------------------------------------------------------

    def _ground(self) -> None:
        hw, sw = self.style.road_half_width_m, self.style.sidewalk_m
        axes = []
        for roads in (self.road_x, self.road_y):
            lo, hi = roads[0] - self.style.margin_m, roads[-1] + self.style.margin_m
            inner = np.arange(roads[0] - 10.0, roads[-1] + 10.0, 2.0)
            outer = np.concatenate(
                [np.arange(lo, roads[0] - 10.0, 5.0), np.arange(hi, roads[-1] + 10.0, -5.0)]
            )
            kerbs = (roads[:, None] + np.array([-hw - 0.02, -hw, hw, hw + 0.02])).ravel()
            axes.append(np.unique(np.round(np.concatenate([inner, outer, kerbs, [lo, hi]]), 4)))
        xs, ys = axes
        gx, gy = np.meshgrid(xs, ys, indexing='ij')
        gz = self.surface(gx, gy)
        nx, ny = gx.shape
        idx = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        tris = np.concatenate(
            [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
        )
        vertices = np.stack([gx, gy, gz], -1).reshape(-1, 3)
        centroid = vertices[tris].mean(1)
        road = self._is_road(centroid[:, 0], centroid[:, 1])
        walk = self._is_road(centroid[:, 0], centroid[:, 1], extra=sw) & ~road
        albedo = self.rng.uniform(-0.04, 0.04, len(tris)).astype(np.float32)
        if self.style.floor is not None:
            label, base = self.style.floor
            self.mesh.add(vertices, tris, label, base + albedo)
            return
        for mask, label, base in (
            (road, Label.ROAD, 0.28),
            (walk, Label.SIDEWALK, 0.33),
            (~road & ~walk, Label.TERRAIN, 0.4),
        ):
            self.mesh.add(vertices, tris[mask], label, base + albedo[mask])

    # ---- blocks --------------------------------------------------------------------------

    def _block_buildings(self, x0, x1, y0, y1) -> None:
        st = self.style
        depth_max = min(st.building_depth_m[1], (min(x1 - x0, y1 - y0)) / 2.0)
        for k, (origin, u, m, length) in enumerate(self._sides(x0, x1, y0, y1)):
            start, end = (0.0, length) if k < 2 else (depth_max, length - depth_max)
            a = start
            while end - a > 6.0:
                if self.rng.random() < 0.12:
                    a += self.rng.uniform(3.0, 10.0)  # a gap between buildings
                    continue
                w = min(self.rng.uniform(*st.frontage_m), end - a)
                depth = self.rng.uniform(st.building_depth_m[0], depth_max)
                height = self.rng.uniform(*st.building_height_m)
                setback = self.rng.uniform(0.0, 2.0)
                self._building((origin, u, m), a, a + w, setback, depth, height, storey=3.2)
                a += w

    def _building(self, frame, a0, a1, setback, depth, height, storey, roof='flat') -> None:
        """Queue a building whose street facade spans a0..a1, `setback` behind the edge."""
        rng = self.rng
        origin, u, m = frame
        recess = 0.25
        mid = origin + u * (a0 + a1) / 2.0 + m * (setback + depth / 2.0)
        corners = [origin + u * a + m * b for a in (a0, a1) for b in (setback, setback + depth)]
        base = float(self.surface(*np.array(corners).T).min()) - 0.5
        ground = float(self.surface(*(origin + u * (a0 + a1) / 2.0 + m * setback)))
        top = ground + height
        albedo = rng.uniform(0.25, 0.6)
        self.local_box(
            Label.BUILDING, frame, a0, a1, setback + recess, setback + depth, base, top, albedo
        )
        if roof == 'gable':
            yaw = np.arctan2(u[1], u[0])
            row = [
                mid[0],
                mid[1],
                top,
                top + rng.uniform(2.0, 3.5),
                a1 - a0 + 0.6,
                depth + 0.6,
                yaw,
            ]
            self.mesh.add_gable_roofs(np.array(row), Label.BUILDING, rng.uniform(0.15, 0.35))
        elif rng.random() < 0.5:  # parapet and maybe a rooftop structure
            self.local_box(
                Label.BUILDING, frame, a0, a1, setback, setback + recess, top, top + 0.8, albedo
            )
            if rng.random() < 0.5:
                w = rng.uniform(3.0, 6.0)
                a = rng.uniform(a0, max(a0, a1 - w))
                b = setback + rng.uniform(2.0, max(2.1, depth - 5.0))
                self.local_box(Label.BUILDING, frame, a, a + w, b, b + 3.0, top, top + 2.5, albedo)
        if rng.random() < 0.4:  # a rear wing of another height: L-shaped or stepped footprint
            w = (a1 - a0) * rng.uniform(0.3, 0.7)
            a = rng.uniform(a0, a1 - w)
            b0 = setback + depth
            self.local_box(
                Label.BUILDING,
                frame,
                a,
                a + w,
                b0 - 1.0,
                b0 + rng.uniform(4.0, 8.0),
                base,
                ground + height * rng.uniform(0.5, 1.2),
                albedo,
            )
        self._facade(frame, a0, a1, setback, recess, ground, base, top, storey, albedo)

    def _facade(self, frame, a0, a1, b, recess, ground, base, top, storey, albedo) -> None:
        """Piers and floor bands in front of the recessed body: windows are the gaps."""
        rng = self.rng
        n_floors = max(1, int((top - ground) / storey))
        floor_h = (top - ground) / n_floors
        n_bays = max(1, int(round((a1 - a0) / rng.uniform(2.8, 3.8))))
        bay = (a1 - a0) / n_bays
        pier = bay * rng.uniform(0.3, 0.45)
        sill, head = rng.uniform(0.7, 1.0), floor_h - rng.uniform(0.4, 0.7)
        face = (b, b + recess)
        for k in range(n_bays + 1):
            lo, hi = max(a0, a0 + k * bay - pier / 2), min(a1, a0 + k * bay + pier / 2)
            self.local_box(Label.BUILDING, frame, lo, hi, *face, base, top, albedo)
        doors = set(
            rng.choice(n_bays, size=min(n_bays, rng.integers(1, 3)), replace=False).tolist()
        )
        balcony = rng.random() < 0.4
        for f in range(n_floors):
            z = ground + f * floor_h
            self.local_box(Label.BUILDING, frame, a0, a1, *face, z + head, z + floor_h, albedo)
            for k in range(n_bays):
                lo, hi = a0 + k * bay, a0 + (k + 1) * bay
                if f == 0 and k in doors:
                    self.local_box(Label.BUILDING, frame, lo, hi, *face, z + 2.3, z + head, albedo)
                    continue
                self.local_box(
                    Label.BUILDING, frame, lo, hi, *face, base if f == 0 else z, z + sill, albedo
                )
                if balcony and f > 0 and (k % 2 == 0):
                    out = b - 1.2
                    rail = rng.uniform(0.2, 0.7)
                    self.local_box(
                        Label.BUILDING,
                        frame,
                        lo + pier / 2,
                        hi - pier / 2,
                        out,
                        b,
                        z - 0.15,
                        z,
                        albedo,
                    )
                    self.local_box(
                        Label.BUILDING,
                        frame,
                        lo + pier / 2,
                        hi - pier / 2,
                        out,
                        out + 0.05,
                        z,
                        z + 1.0,
                        rail,
                    )

    def _block_houses(self, x0, x1, y0, y1) -> None:
        st, rng = self.style, self.rng
        for k, (origin, u, m, length) in enumerate(self._sides(x0, x1, y0, y1)):
            margin = 12.0 if k >= 2 else 0.0
            a = margin
            while length - margin - a > 12.0:
                lot = min(rng.uniform(*st.frontage_m), length - margin - a)
                frame = (origin, u, m)
                if rng.random() < 0.85:
                    w = lot * rng.uniform(0.45, 0.65)
                    h0 = a + rng.uniform(1.0, lot - w - 1.0)
                    setback = rng.uniform(4.0, 8.0)
                    height = rng.uniform(*st.building_height_m)
                    self._building(
                        frame,
                        h0,
                        h0 + w,
                        setback,
                        rng.uniform(*st.building_depth_m),
                        height,
                        storey=2.8,
                        roof='gable',
                    )
                    self._garden_edge(frame, a, a + lot)
                    self._garden_plants(frame, a, a + lot, setback)
                a += lot

    def _garden_edge(self, frame, a0, a1) -> None:
        """Fence, hedge, low wall or nothing along a lot's street edge, with a gate gap."""
        rng = self.rng
        gate = rng.uniform(a0 + 1.0, a1 - 4.0)
        kind = rng.choice(['fence', 'hedge', 'wall', 'none'], p=[0.4, 0.3, 0.15, 0.15])
        for lo, hi in ((a0, gate), (gate + 3.0, a1)):
            if kind == 'fence':
                self._fence(frame, lo, hi, 0.3, rng.uniform(1.0, 1.8))
            elif kind in ('hedge', 'wall'):
                label = Label.VEGETATION if kind == 'hedge' else Label.WALL
                height = rng.uniform(1.0, 1.8) if kind == 'hedge' else rng.uniform(0.8, 1.5)
                self._segments(
                    frame,
                    lo,
                    hi,
                    0.3,
                    0.8 if kind == 'hedge' else 0.3,
                    height,
                    label,
                    0.5 if kind == 'hedge' else rng.uniform(0.3, 0.5),
                )

    def _segments(self, frame, a0, a1, b, thickness, height, label, albedo, step=3.0) -> None:
        """Queue a wall-like run from a0 to a1, cut into short boxes that follow the terrain."""
        origin, u, m = frame
        edges = np.linspace(a0, a1, max(2, int(np.ceil((a1 - a0) / step)) + 1))
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            z = float(self.surface(*(origin + u * (lo + hi) / 2 + m * b)))
            self.local_box(label, frame, lo, hi, b, b + thickness, z - 0.3, z + height, albedo)

    def _fence(self, frame, a0, a1, b, height) -> None:
        """Queue a fence: posts every 2.5 m joined by two rails."""
        origin, u, m = frame
        posts = np.linspace(a0, a1, max(2, int(np.ceil((a1 - a0) / 2.5)) + 1))
        albedo = self.rng.uniform(0.2, 0.5)
        for k, a in enumerate(posts):
            z = float(self.surface(*(origin + u * a + m * b)))
            self.local_box(
                Label.FENCE, frame, a - 0.05, a + 0.05, b, b + 0.1, z - 0.3, z + height, albedo
            )
            if k + 1 < len(posts):
                for rail in (0.3, height - 0.15):
                    self.local_box(
                        Label.FENCE,
                        frame,
                        a,
                        posts[k + 1],
                        b + 0.03,
                        b + 0.07,
                        z + rail,
                        z + rail + 0.1,
                        albedo,
                    )

    def _garden_plants(self, frame, a0, a1, setback) -> None:
        origin, u, m = frame
        rng = self.rng
        n_bushes, n_trees = rng.integers(0, 4), rng.integers(0, 3)
        pa = rng.uniform(a0 + 1.0, a1 - 1.0, n_bushes + n_trees)
        pb = rng.uniform(1.5, setback - 0.5, n_bushes + n_trees)
        xy = origin + pa[:, None] * u + pb[:, None] * m
        self._bushes(xy[:n_bushes])
        self._trees(xy[n_bushes:], big=False)

    def _block_park(self, x0, x1, y0, y1, density=1 / 150.0) -> None:
        rng = self.rng
        area = (x1 - x0) * (y1 - y0)
        n = rng.poisson(area * density)
        xy = np.stack([rng.uniform(x0 + 2, x1 - 2, n), rng.uniform(y0 + 2, y1 - 2, n)], 1)
        self._trees(xy, big=True)
        nb = rng.poisson(area * density)
        self._bushes(
            np.stack([rng.uniform(x0 + 1, x1 - 1, nb), rng.uniform(y0 + 1, y1 - 1, nb)], 1)
        )
        if rng.random() < 0.5:
            for origin, u, m, length in self._sides(x0, x1, y0, y1):
                self._fence((origin, u, m), 0.0, length, 0.3, rng.uniform(1.0, 2.0))

    def _block_forest(self, x0, x1, y0, y1) -> None:
        self._block_park(x0, x1, y0, y1, density=1 / 45.0)

    def _block_parking(self, x0, x1, y0, y1) -> None:
        rng = self.rng
        rows = np.arange(y0 + 6.0, y1 - 6.0, 7.0)
        slots = np.arange(x0 + 4.0, x1 - 4.0, 2.6)
        sx, sy = np.meshgrid(slots, rows, indexing='ij')
        taken = rng.random(sx.shape) < 0.7
        self._cars(np.stack([sx[taken], sy[taken]], 1), np.full(taken.sum(), np.pi / 2))
        if rng.random() < 0.6:
            height = rng.uniform(1.8, 3.0)
            for origin, u, m, length in self._sides(x0, x1, y0, y1):
                gap = rng.uniform(0.0, length - 8.0)
                for lo, hi in ((0.0, gap), (gap + 8.0, length)):
                    self._segments(
                        (origin, u, m), lo, hi, 0.3, 0.3, height, Label.WALL, 0.35, step=5.0
                    )

    def _block_open(self, x0, x1, y0, y1) -> None:
        rng = self.rng
        nb = rng.poisson((x1 - x0) * (y1 - y0) / 600.0)
        self._bushes(
            np.stack([rng.uniform(x0 + 1, x1 - 1, nb), rng.uniform(y0 + 1, y1 - 1, nb)], 1)
        )
        if rng.random() < 0.4:
            origin, u, m, length = self._sides(x0, x1, y0, y1)[rng.integers(4)]
            self._segments(
                (origin, u, m),
                0.0,
                length,
                0.5,
                0.3,
                rng.uniform(2.0, 3.0),
                Label.WALL,
                0.4,
                step=5.0,
            )

    def _finish_streets(self) -> None:
        self._margin()
        self._streets()

    def _margin(self) -> None:
        """Scattered trees and bushes on the open land around the road grid."""
        rng = self.rng
        lo = np.array([self.road_x[0], self.road_y[0]]) - self.style.margin_m
        hi = np.array([self.road_x[-1], self.road_y[-1]]) + self.style.margin_m
        n = rng.poisson(np.prod(hi - lo) / 800.0)
        xy = rng.uniform(lo, hi, (n, 2))
        inside = np.all(
            (xy > np.array([self.road_x[0], self.road_y[0]]) - 10.0)
            & (xy < np.array([self.road_x[-1], self.road_y[-1]]) + 10.0),
            axis=1,
        )
        self._trees(xy[~inside][: n // 2], big=True)
        self._bushes(xy[~inside][n // 2 :])

    # ---- objects -------------------------------------------------------------------------

    def _trees(self, xy: np.ndarray, big: bool) -> None:
        """Trunks with irregular crowns of one to three blobs."""
        rng = self.rng
        n = len(xy)
        if n == 0:
            return
        ground = self.surface(xy[:, 0], xy[:, 1])
        radius = rng.uniform(2.0, 4.0, n) if big else rng.uniform(1.5, 2.8, n)
        trunk_h = rng.uniform(1.8, 3.5, n) + 0.3 * radius
        self.mesh.add_prisms(
            xy,
            ground - 0.3,
            ground + trunk_h + 0.5 * radius,
            rng.uniform(0.1, 0.3, n),
            Label.TRUNK,
            rng.uniform(0.2, 0.4, n),
        )
        centers, radii = [], []
        for k in range(n):
            for j in range(rng.integers(1, 4)):
                offset = rng.uniform(-0.5, 0.5, 3) * radius[k] * (j > 0)
                c = (
                    np.array([xy[k, 0], xy[k, 1], ground[k] + trunk_h[k] + 0.8 * radius[k]])
                    + offset
                )
                r = radius[k] * rng.uniform(0.6, 1.0) * np.array([1.0, 1.0, rng.uniform(0.7, 1.1)])
                centers.append(c)
                radii.append(r)
        self.mesh.add_blobs(
            np.array(centers),
            np.array(radii),
            rng,
            Label.VEGETATION,
            rng.uniform(0.35, 0.6, len(centers)),
            roughness=0.3,
        )

    def _bushes(self, xy: np.ndarray) -> None:
        rng = self.rng
        n = len(xy)
        if n == 0:
            return
        ground = self.surface(xy[:, 0], xy[:, 1])
        r = rng.uniform(0.5, 1.4, n)
        radii = np.stack([r * rng.uniform(0.8, 1.5, n), r, r * rng.uniform(0.5, 0.9, n)], 1)
        centers = np.stack([xy[:, 0], xy[:, 1], ground + 0.5 * radii[:, 2]], 1)
        self.mesh.add_blobs(centers, radii, rng, Label.VEGETATION, rng.uniform(0.35, 0.6, n))

    def _cars(self, xy: np.ndarray, yaw: np.ndarray) -> None:
        """Parked cars: body, cabin and four wheels."""
        rng = self.rng
        for (x, y), heading in zip(xy, yaw + rng.normal(0.0, 0.03, len(yaw)), strict=True):
            length, width, height = (
                rng.uniform(3.9, 4.9),
                rng.uniform(1.7, 1.9),
                rng.uniform(1.4, 1.6),
            )
            z = float(self.surface(x, y))
            c, s = np.cos(heading), np.sin(heading)
            paint = rng.uniform(0.1, 0.6)
            self.box(Label.CAR, x, y, z + 0.3, z + 0.95, length, width, heading, paint)
            back = -0.08 * length
            self.box(
                Label.CAR,
                x + c * back,
                y + s * back,
                z + 0.95,
                z + height,
                0.55 * length,
                width - 0.15,
                heading,
                paint,
            )
            for fx in (-0.33, 0.33):
                for fy in (-1.0, 1.0):
                    lx, ly = fx * length, fy * (width / 2 - 0.11)
                    self.box(
                        Label.CAR,
                        x + c * lx - s * ly,
                        y + s * lx + c * ly,
                        z - 0.05,
                        z + 0.65,
                        0.65,
                        0.22,
                        heading,
                        0.05,
                    )

    def _light(self, x, y, toward: np.ndarray) -> None:
        """Queue a street light at (x, y), its arm reaching `toward` (unit xy) over the road."""
        z = float(self.surface(x, y))
        h = self.rng.uniform(6.0, 8.0)
        self.mesh.add_prisms(np.array([[x, y]]), z - 0.3, z + h, 0.1, Label.POLE, 0.4)
        yaw = np.arctan2(toward[1], toward[0])
        self.box(
            Label.POLE,
            x + toward[0] * 0.9,
            y + toward[1] * 0.9,
            z + h - 0.1,
            z + h,
            1.8,
            0.1,
            yaw,
            0.4,
        )
        self.box(
            Label.POLE,
            x + toward[0] * 1.7,
            y + toward[1] * 1.7,
            z + h - 0.25,
            z + h - 0.1,
            0.6,
            0.3,
            yaw,
            0.6,
        )

    def _sign(self, x, y, facing: float) -> None:
        """Queue a sign post with a retro-reflective plate facing direction `facing` (rad)."""
        z = float(self.surface(x, y))
        h = self.rng.uniform(2.2, 2.8)
        self.mesh.add_prisms(np.array([[x, y]]), z - 0.3, z + h, 0.04, Label.POLE, 0.4)
        self.box(Label.SIGN, x, y, z + h - 0.1, z + h + 0.6, 0.04, 0.7, facing, 0.9)

    def _streets(self) -> None:
        """Along every road, both sides: lights, trees, parked cars; signs at corners."""
        hw, rng = self.style.road_half_width_m, self.rng
        for roads, cross, along in (
            (self.road_x, self.road_y, np.array([0.0, 1.0])),
            (self.road_y, self.road_x, np.array([1.0, 0.0])),
        ):
            for c in roads:
                for side in (-1.0, 1.0):
                    self._street_side(c, side, cross, along)
        for x in self.road_x:
            for y in self.road_y:
                for sx in (-1.0, 1.0):
                    for sy in (-1.0, 1.0):
                        if rng.random() < 0.25:
                            self._sign(
                                x + sx * (hw + 0.4), y + sy * (hw + 0.4), rng.uniform(0, np.pi)
                            )

    def _street_side(self, c: float, side: float, cross: np.ndarray, along: np.ndarray) -> None:
        """Queue the furniture of one side of the road at offset `c` running along `along`."""
        st, rng = self.style, self.rng
        hw, sw = st.road_half_width_m, st.sidewalk_m
        normal = along[::-1]

        def at(t: np.ndarray, off: float) -> np.ndarray:
            return (normal * (c + side * off))[None] + along[None] * t[:, None]

        def clear(t: np.ndarray, pad: float) -> np.ndarray:
            return np.abs(t[:, None] - cross).min(1) > hw + sw + pad

        spacing = st.light_spacing_m
        t = np.arange(cross[0] - st.margin_m / 2, cross[-1] + st.margin_m / 2, spacing)
        t = t + (side > 0) * spacing / 2
        for xy in at(t[clear(t, 1.0)], hw + 0.6 if sw > 0 else hw + 2.0):
            self._light(xy[0], xy[1], -side * normal)
        t = np.arange(cross[0], cross[-1], rng.uniform(8.0, 14.0)) + rng.uniform(0, 5)
        t = t[clear(t, 2.0) & (rng.random(len(t)) < st.street_tree_prob)]
        self._trees(at(t, hw + 0.6 * sw if sw > 0 else hw + 4.0), big=False)
        if st.parked_car_prob > 0:
            t = np.arange(cross[0], cross[-1], 6.2) + rng.uniform(0, 3)
            t = t[clear(t, 8.0) & (rng.random(len(t)) < st.parked_car_prob)]
            yaw = np.arctan2(along[1], along[0]) + (np.pi if side < 0 else 0.0)
            self._cars(at(t, hw - 1.1), np.full(len(t), yaw))


# Every block kind a style's `block_kinds` may name, and every `scene` finisher: the generator
# calls them through these tables (explicit, so a reader finds each caller).
BLOCK_KINDS = {
    'buildings': _Generator._block_buildings,
    'houses': _Generator._block_houses,
    'park': _Generator._block_park,
    'forest': _Generator._block_forest,
    'parking': _Generator._block_parking,
    'open': _Generator._block_open,
    'rooms': _Generator._block_rooms,
    'hall': _Generator._block_hall,
    'structure': _Generator._block_structure,
    'piles': _Generator._block_piles,
    'containers': _Generator._block_containers,
    'yard': _Generator._block_yard,
    'woods': _Generator._block_woods,
    'clearing': _Generator._block_clearing,
}
SCENE_FINISHERS = {
    'streets': _Generator._finish_streets,
    'indoor': _Generator._finish_indoor,
    'construction': _Generator._finish_construction,
    'forest': _Generator._finish_forest,
}
