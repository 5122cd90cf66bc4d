"""Blocks of the scenes beyond streets: indoor floors, building sites and forests.

`SceneBlocks` is mixed into the world generator (`skd_ros.sim.world`), which calls a
`_block_<kind>(x0, x1, y0, y1)` for every block between the grid's corridors, aisles or trails
and then a `_finish_<scene>()`, through its `BLOCK_KINDS` and `SCENE_FINISHERS` tables; the
methods queue primitives with the generator's `box`, `local_box`, `mesh` and `rng` (all numbers
drawn from it, so a world stays deterministic).

- indoor: blocks of rooms (walls with doors along the corridors, partitions, desks, cabinets,
  shelves) or halls (pillars, racks, pallets, a 6-10 m ceiling); corridor ceilings at one
  height per world (2.7-3.5 m) with lights and ducts; exterior walls around it all.
- construction: concrete frames (columns, slabs, 1-3 storeys) with scaffolding, material piles,
  containers and site cabins, yards of pallets, barrels, formwork and rebar; a 2.4 m hoarding.
- forest: woods (tall trunks, high crowns, undergrowth, fallen logs, rocks) and clearings on
  rolling ground, with woods beyond the trail grid too.
"""

from functools import cached_property

import numpy as np

from skd_ros.sim.mesh import Label

_WALL_M = 0.15  # interior wall thickness
_SLAB_M = 0.3  # ceiling and floor slab thickness


class SceneBlocks:
    """The scene block kinds and finishers (a mixin of the world generator)."""

    def _spot(self, x0, x1, y0, y1, pad: float, n: int | None = None):
        """Draw x, y uniformly in a block, `pad` from its edges (less in a narrow block)."""
        px, py = min(pad, 0.45 * (x1 - x0)), min(pad, 0.45 * (y1 - y0))
        return self.rng.uniform(x0 + px, x1 - px, n), self.rng.uniform(y0 + py, y1 - py, n)

    # ---- indoor --------------------------------------------------------------------------

    @cached_property
    def ceiling_m(self) -> float:
        """Corridor and room ceiling height of this indoor world."""
        return float(self.rng.uniform(2.7, 3.5))

    def _walls_with_doors(self, frame, length: float, height: float) -> None:
        """Queue a wall along a block edge, cut by 1 m doorways (some shut by a recessed door)."""
        rng = self.rng
        a = 0.0
        while a < length:
            run = min(rng.uniform(2.5, 7.0), length - a)
            self.local_box(Label.WALL, frame, a, a + run, 0.0, _WALL_M, 0.0, height, 0.5)
            a += run
            if length - a > 1.5:
                if rng.random() < 0.3:  # a closed door, 5 cm behind the wall face
                    self.local_box(Label.WALL, frame, a, a + 1.0, 0.05, 0.1, 0.0, 2.1, 0.3)
                self.local_box(Label.WALL, frame, a, a + 1.0, 0.0, _WALL_M, 2.1, height, 0.5)
                a += 1.0

    def _furniture(self, x0, x1, y0, y1, density: float) -> None:
        """Desks, cabinets and shelves at random places and axis-aligned headings."""
        rng = self.rng
        n = rng.poisson((x1 - x0) * (y1 - y0) * density)
        kinds = np.array([[1.6, 0.8, 0.75], [0.5, 1.0, 2.0], [2.0, 0.4, 2.2], [0.6, 0.6, 1.1]])
        size = kinds[rng.integers(len(kinds), size=n)]
        cx, cy = self._spot(x0, x1, y0, y1, 1.0, n)
        yaw = rng.integers(2, size=n) * np.pi / 2
        albedo = rng.uniform(0.2, 0.6, n)
        rows = np.stack([cx, cy, np.zeros(n), size[:, 2], size[:, 0], size[:, 1], yaw], 1)
        self.mesh.add_boxes(rows, Label.CLUTTER, albedo)

    def _block_rooms(self, x0, x1, y0, y1) -> None:
        h = self.ceiling_m
        for origin, u, m, length in self._sides(x0, x1, y0, y1):
            self._walls_with_doors((origin, u, m), length, h)
        # One partition across the longer side, with a doorway.
        if max(x1 - x0, y1 - y0) > 9.0:
            across_x = (x1 - x0) > (y1 - y0)
            frame = (
                (np.array([(x0 + x1) / 2, y0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]))
                if across_x
                else (np.array([x0, (y0 + y1) / 2]), np.array([1.0, 0.0]), np.array([0.0, 1.0]))
            )
            self._walls_with_doors(frame, (y1 - y0) if across_x else (x1 - x0), h)
        self._furniture(x0, x1, y0, y1, density=1 / 10.0)
        self.box(Label.CEILING, (x0 + x1) / 2, (y0 + y1) / 2, h, h + _SLAB_M, x1 - x0, y1 - y0)

    def _block_hall(self, x0, x1, y0, y1) -> None:
        rng, h = self.rng, self.ceiling_m
        top = rng.uniform(6.0, 10.0)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        self.box(Label.CEILING, cx, cy, top, top + _SLAB_M, x1 - x0, y1 - y0, albedo=0.4)
        for origin, u, m, length in self._sides(x0, x1, y0, y1):  # the step up from corridors
            self.local_box(Label.WALL, (origin, u, m), 0.0, length, 0.0, _WALL_M, h, top, 0.5)
        spacing = rng.uniform(5.0, 7.0)
        px, py = np.meshgrid(
            np.arange(x0 + spacing / 2, x1 - 1.0, spacing),
            np.arange(y0 + spacing / 2, y1 - 1.0, spacing),
        )
        for x, y in zip(px.ravel(), py.ravel(), strict=True):
            self.box(Label.BUILDING, x, y, 0.0, top, 0.5, 0.5, albedo=0.45)
        for _ in range(rng.integers(0, 4) if x1 - x0 > 7.0 else 0):  # shelving in rows along x
            length = rng.uniform(3.0, x1 - x0 - 4.0)
            x = rng.uniform(x0 + 1.5 + length / 2, x1 - 1.5 - length / 2)
            y = rng.uniform(y0 + 1.5, y1 - 1.5)
            height = rng.uniform(2.0, 4.0)
            self.box(Label.CLUTTER, x, y, 0.0, height, length, 1.0, 0.0, rng.uniform(0.2, 0.5))
        self._furniture(x0, x1, y0, y1, density=1 / 30.0)

    def _finish_indoor(self) -> None:
        rng, h, hw = self.rng, self.ceiling_m, self.style.road_half_width_m
        xs, ys = self.road_x, self.road_y
        lo_x, hi_x, lo_y, hi_y = xs[0] - hw, xs[-1] + hw, ys[0] - hw, ys[-1] + hw
        for c in xs:  # corridor ceilings, lights every 4 m, ducts in some corridors
            self.box(Label.CEILING, c, (lo_y + hi_y) / 2, h, h + _SLAB_M, 2 * hw, hi_y - lo_y)
            for t in np.arange(lo_y + 2.0, hi_y, 4.0):
                self.box(Label.CEILING, c, t, h - 0.08, h, 0.3, 1.2, albedo=0.8)
            if rng.random() < 0.5:
                self.box(Label.CLUTTER, c + 0.6 * hw, (lo_y + hi_y) / 2, h - 0.7, h - 0.3,
                         0.4, hi_y - lo_y)  # fmt: skip
        for c in ys:
            self.box(Label.CEILING, (lo_x + hi_x) / 2, c, h, h + _SLAB_M, hi_x - lo_x, 2 * hw)
            for t in np.arange(lo_x + 2.0, hi_x, 4.0):
                self.box(Label.CEILING, t, c, h - 0.08, h, 1.2, 0.3, albedo=0.8)
            if rng.random() < 0.5:
                self.box(Label.CLUTTER, (lo_x + hi_x) / 2, c + 0.6 * hw, h - 0.7, h - 0.3,
                         hi_x - lo_x, 0.4)  # fmt: skip
        for origin, u, m, length in self._sides(lo_x, hi_x, lo_y, hi_y):  # exterior walls
            self.local_box(Label.BUILDING, (origin, u, m), -0.3, length + 0.3, -0.3, 0.0,
                           0.0, h + _SLAB_M, 0.45)  # fmt: skip

    # ---- construction site ---------------------------------------------------------------

    def _block_structure(self, x0, x1, y0, y1) -> None:
        """Queue a concrete frame (columns, slabs) with scaffolding along one or two sides."""
        rng = self.rng
        inset, bay, storey = 1.5, rng.uniform(4.5, 6.0), 3.2
        fx0, fx1, fy0, fy1 = x0 + inset, x1 - inset, y0 + inset, y1 - inset
        ground = float(self.surface(np.array([fx0, fx1]), np.array([fy0, fy1])).max())
        levels = int(rng.integers(1, 4))
        cols_x = np.linspace(fx0, fx1, max(2, int((fx1 - fx0) / bay) + 1))
        cols_y = np.linspace(fy0, fy1, max(2, int((fy1 - fy0) / bay) + 1))
        top = ground + levels * storey + rng.uniform(0.0, storey)  # top columns stick out
        for x in cols_x:
            for y in cols_y:
                self.box(Label.BUILDING, x, y, ground - 0.5, top, 0.4, 0.4, albedo=0.5)
        for k in range(1, levels + 1):
            z = ground + k * storey
            share = 1.0 if k < levels else rng.uniform(0.4, 1.0)  # the top slab is unfinished
            self.box(Label.BUILDING, fx0 + share * (fx1 - fx0) / 2, (fy0 + fy1) / 2, z - 0.25,
                     z, share * (fx1 - fx0), fy1 - fy0, albedo=0.5)  # fmt: skip
        sides = self._sides(fx0, fx1, fy0, fy1)
        for s in rng.choice(4, size=int(rng.integers(1, 3)), replace=False):
            origin, u, m, length = sides[s]
            self._scaffold((origin - 1.2 * m, u, m), length, ground, levels * storey + 1.0)

    def _scaffold(self, frame, length: float, ground: float, height: float) -> None:
        """Standards every 2 m in two rows, ledgers and planks at every 2 m lift."""
        origin, u, m = frame
        a = np.arange(0.0, length + 0.01, 2.0)
        for b in (0.0, 0.9):
            xy = origin + a[:, None] * u + b * m
            self.mesh.add_prisms(xy, ground - 0.3, ground + height, 0.03, Label.SCAFFOLD, 0.55)
            for z in np.arange(ground + 2.0, ground + height, 2.0):
                self.local_box(Label.SCAFFOLD, frame, 0.0, length, b - 0.03, b + 0.03, z - 0.05,
                               z, 0.55)  # fmt: skip
        for z in np.arange(ground + 2.0, ground + height, 2.0):
            self.local_box(Label.SCAFFOLD, frame, 0.0, length, 0.05, 0.85, z, z + 0.04, 0.35)

    def _block_piles(self, x0, x1, y0, y1) -> None:
        """Heaps of sand and gravel, pallet stacks and bundles of rebar."""
        rng = self.rng
        n = int(rng.integers(3, 7))
        xy = np.stack(self._spot(x0, x1, y0, y1, 3.0, n), 1)
        r = rng.uniform(1.0, 3.0, n)
        radii = np.stack([r, r * rng.uniform(0.7, 1.2, n), rng.uniform(0.6, 2.0, n)], 1)
        centers = np.column_stack([xy, self.surface(xy[:, 0], xy[:, 1])])  # half buried
        self.mesh.add_blobs(centers, radii, rng, Label.CLUTTER, rng.uniform(0.2, 0.4, n), 0.15)
        self._pallets(x0, x1, y0, y1, count=int(rng.integers(5, 15)))
        for _ in range(int(rng.integers(2, 6))):
            x, y = self._spot(x0, x1, y0, y1, 4.0)
            z = float(self.surface(x, y))
            self.box(Label.CLUTTER, x, y, z, z + 0.3, 6.0, 0.4, rng.uniform(0, np.pi), 0.25)

    def _pallets(self, x0, x1, y0, y1, count: int) -> None:
        """Stacks of 1-8 pallets (loaded or bare) at random places."""
        rng = self.rng
        for _ in range(count):
            x, y = self._spot(x0, x1, y0, y1, 1.0)
            z = float(self.surface(x, y))
            height = 0.15 * int(rng.integers(1, 9))
            self.box(Label.CLUTTER, x, y, z, z + height, 1.2, 0.8, rng.integers(2) * np.pi / 2,
                     rng.uniform(0.3, 0.6))  # fmt: skip

    def _block_containers(self, x0, x1, y0, y1) -> None:
        """Shipping containers (some stacked two high) and site cabins."""
        rng = self.rng
        for _ in range(int(rng.integers(3, 8))):
            x, y = self._spot(x0, x1, y0, y1, 3.5)
            z = float(self.surface(x, y))
            yaw = rng.integers(2) * np.pi / 2 + rng.normal(0.0, 0.03)
            cabin = rng.random() < 0.4
            size = (6.0, 2.5, 2.7) if cabin else (6.06, 2.44, 2.59)
            stack = 2 if rng.random() < 0.3 else 1
            for k in range(stack):
                self.box(Label.CLUTTER, x, y, z + k * size[2], z + (k + 1) * size[2], size[0],
                         size[1], yaw, rng.uniform(0.15, 0.6))  # fmt: skip
        self._pallets(x0, x1, y0, y1, count=int(rng.integers(3, 10)))

    def _block_yard(self, x0, x1, y0, y1) -> None:
        """Pallets, barrels, standing formwork panels and stored pipes."""
        rng = self.rng
        area = (x1 - x0) * (y1 - y0)
        self._pallets(x0, x1, y0, y1, count=rng.poisson(area / 12.0))
        n = rng.poisson(area / 25.0)
        xy = np.stack(self._spot(x0, x1, y0, y1, 1.0, n), 1)
        ground = self.surface(xy[:, 0], xy[:, 1])
        self.mesh.add_prisms(xy, ground, ground + 0.9, 0.3, Label.CLUTTER, 0.4)
        for _ in range(rng.poisson(area / 20.0)):
            x, y = self._spot(x0, x1, y0, y1, 2.0)
            z = float(self.surface(x, y))
            self.box(Label.CLUTTER, x, y, z, z + 1.2, 2.4, 0.1, rng.uniform(0, np.pi), 0.5)

    def _finish_construction(self) -> None:
        hw = self.style.road_half_width_m
        lo_x, hi_x = self.road_x[0] - hw - 1.0, self.road_x[-1] + hw + 1.0
        lo_y, hi_y = self.road_y[0] - hw - 1.0, self.road_y[-1] + hw + 1.0
        for origin, u, m, length in self._sides(lo_x, hi_x, lo_y, hi_y):
            self._segments((origin, u, m), 0.0, length, -0.05, 0.05, 2.4, Label.FENCE, 0.45)

    # ---- forest --------------------------------------------------------------------------

    def _woods(self, x0, x1, y0, y1, tree_m2: float) -> None:
        """Forest trees (one per `tree_m2` square metres), undergrowth, logs and rocks."""
        rng = self.rng
        area = (x1 - x0) * (y1 - y0)

        def scatter(n):
            return np.stack(self._spot(x0, x1, y0, y1, 0.5, n), 1)

        xy = scatter(rng.poisson(area / tree_m2))
        n = len(xy)
        ground = self.surface(xy[:, 0], xy[:, 1])
        height = rng.uniform(10.0, 22.0, n)
        self.mesh.add_prisms(xy, ground - 0.3, ground + height, rng.uniform(0.1, 0.35, n),
                             Label.TRUNK, rng.uniform(0.2, 0.4, n))  # fmt: skip
        radius = rng.uniform(1.5, 3.0, n)
        crown_z = ground + height - radius * rng.uniform(0.6, 1.0, n)
        radii = np.stack([radius, radius * rng.uniform(0.8, 1.2, n), radius * 1.3], 1)
        self.mesh.add_blobs(np.column_stack([xy, crown_z]), radii, rng, Label.VEGETATION,
                            rng.uniform(0.35, 0.6, n), roughness=0.35)  # fmt: skip
        self._bushes(scatter(rng.poisson(area / 40.0)))
        logs = scatter(rng.poisson(area / 300.0))
        for x, y in logs:
            z = float(self.surface(x, y))
            self.box(Label.TRUNK, x, y, z - 0.1, z + 0.3, rng.uniform(3.0, 8.0), 0.35,
                     rng.uniform(0, np.pi), rng.uniform(0.2, 0.4))  # fmt: skip
        rocks = scatter(rng.poisson(area / 200.0))
        r = rng.uniform(0.3, 1.0, len(rocks))
        centers = np.column_stack([rocks, self.surface(rocks[:, 0], rocks[:, 1])])
        self.mesh.add_blobs(centers, np.stack([r, r * 0.8, r * 0.6], 1), rng, Label.CLUTTER,
                            rng.uniform(0.25, 0.45, len(rocks)), roughness=0.3)  # fmt: skip

    def _block_woods(self, x0, x1, y0, y1) -> None:
        self._woods(x0, x1, y0, y1, tree_m2=20.0)

    def _block_clearing(self, x0, x1, y0, y1) -> None:
        self._woods(x0, x1, y0, y1, tree_m2=200.0)

    def _finish_forest(self) -> None:
        """Woods all round the trail grid, out to the edge of the terrain."""
        hw, margin = self.style.road_half_width_m, self.style.margin_m
        ax0, ax1 = self.road_x[0] - hw, self.road_x[-1] + hw
        ay0, ay1 = self.road_y[0] - hw, self.road_y[-1] + hw
        for x0, x1, y0, y1 in (
            (ax0 - margin, ax1 + margin, ay0 - margin, ay0),
            (ax0 - margin, ax1 + margin, ay1, ay1 + margin),
            (ax0 - margin, ax0, ay0, ay1),
            (ax1, ax1 + margin, ay0, ay1),
        ):
            self._woods(x0, x1, y0, y1, tree_m2=20.0)
