"""The static world mosaic: textured ground, the trail, water, rocks, trees, barriers, benches.

Every object is a polygon in world pixels with a class from the paper's nine; the
world RGB (float32) and the world class mask (uint8 ids) are painted together so
they agree pixel for pixel. Placement is by rejection sampling inside the area the
camera sees, away from the trail (which stays traversable background) and from
other objects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from scenes.classes import ClassMap
from synthetic import textures as tx
from synthetic.camera import Trail
from synthetic.config import SyntheticConfig
from synthetic.paint import Shader, paint, rect, transform

CLASSES = ClassMap()
SUN = np.array([0.8, 0.55])  # shadow direction (world px per unit height), to lower right


@dataclass(frozen=True)
class SceneObject:
    """A labelled polygon: class name and (K, 2) float64 world pixels."""

    label: str
    polygon: NDArray[np.float64]


class Placer:
    """Rejection sampling of non-overlapping footprints inside the area the camera can see."""

    def __init__(self, coverage: BaseGeometry, trail: Trail, rng: np.random.Generator,
                 trail_margin_px: float) -> None:
        self.coverage = coverage
        self.rng = rng
        self.bounds = coverage.bounds
        line = LineString(trail.xy[::4])
        self.trail_zone = line.buffer(trail.half_width_px + trail_margin_px)
        self.taken: list[BaseGeometry] = []
        shapely.prepare(self.trail_zone)

    def free(self, geom: BaseGeometry, gap_px: float, *, on_trail: bool = False) -> bool:
        """``geom`` lies in the covered area, off the trail (unless ``on_trail``) and
        ``gap_px`` from everything placed before."""
        if not self.coverage.contains(geom.centroid) or (not on_trail and geom.intersects(self.trail_zone)):
            return False
        grown = geom.buffer(gap_px)
        return not any(grown.intersects(g) for g in self.taken)

    def sample_point(self) -> NDArray[np.float64]:
        x0, y0, x1, y1 = self.bounds
        return np.array([self.rng.uniform(x0, x1), self.rng.uniform(y0, y1)])

    def take(self, geom: BaseGeometry) -> None:
        self.taken.append(geom)


def blob(cx: float, cy: float, r: float, rng: np.random.Generator, roughness: float = 0.25,
         n: int = 40) -> NDArray[np.float64]:
    """(n, 2) irregular closed outline of mean radius ``r`` around (cx, cy)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    radius = np.ones(n)
    for k in (2, 3, 5):
        radius += roughness / k * rng.uniform(0.5, 1.0) * np.sin(k * t + rng.uniform(0, 2 * np.pi))
    return np.column_stack([cx + r * radius * np.cos(t), cy + r * radius * np.sin(t)])


def _poly_xy(geom: BaseGeometry) -> NDArray[np.float64]:
    if geom.geom_type == "MultiPolygon":
        geom = max(geom.geoms, key=lambda g: g.area)
    return np.asarray(geom.exterior.coords, dtype=np.float64)[:-1]


def _ground(cfg: SyntheticConfig, shape: tuple[int, int], trail: Trail, rng: np.random.Generator
            ) -> NDArray[np.float32]:
    """(H, W, 3) float32 0-255 grass/meadow with dirt patches and the gravel trail."""
    h, w = shape
    grass = 0.6 * tx.tiled(tx.detail("grass"), shape, rng) \
        + 0.4 * tx.tiled(tx.detail("grass", 0.6), shape, rng) \
        + 0.35 * tx.tiled(tx.detail("grass", 2.0), shape, rng)
    field = tx.smooth_noise(shape, max(h, w) / 5, rng)
    field2 = tx.smooth_noise(shape, max(h, w) / 12, rng)
    lush = np.array([62, 98, 38], np.float32)
    dry = np.array([128, 122, 66], np.float32)
    dark = np.array([44, 72, 30], np.float32)
    a = np.clip(0.5 + 0.5 * field, 0, 1)[..., None]
    b = np.clip(0.5 * field2, 0, 1)[..., None]
    base = lush * (1 - a) + dry * a
    base = base * (1 - b) + dark * b
    rgb = base * (1.0 + 0.28 * grass[..., None])
    # bare soil patches: gravel texture where a third noise field is high
    soil_mask = np.clip((tx.smooth_noise(shape, max(h, w) / 9, rng) - 0.6) * 3.0, 0, 1)[..., None]
    gravel = tx.tiled(tx.detail("gravel"), shape, rng)
    soil = np.array([118, 96, 70], np.float32) * (1.0 + 0.3 * gravel[..., None])
    rgb = rgb * (1 - soil_mask) + soil * soil_mask
    # the trail: distance to the centreline, edge roughened by noise
    centre = np.full(shape, 255, np.uint8)
    pts = np.round(trail.xy[::2]).astype(np.int32)
    cv2.polylines(centre, [pts], False, 0, 1)
    dist = cv2.distanceTransform(centre, cv2.DIST_L2, 5)
    edge = trail.half_width_px * (1.0 + 0.15 * tx.smooth_noise(shape, 60, rng))
    alpha = np.clip((edge - dist) / 3.0 + 0.5, 0, 1)[..., None]
    gravel2 = 0.7 * tx.tiled(tx.detail("gravel", 0.35), shape, rng) \
        + 0.3 * tx.tiled(tx.detail("gravel", 0.8), shape, rng)
    dirt = 1.0 + 0.08 * tx.smooth_noise(shape, 40, rng)[..., None]
    trail_rgb = np.array([146, 124, 94], np.float32) * dirt * (1.0 + 0.3 * gravel2[..., None])
    rut = np.exp(-((dist / trail.half_width_px - 0.45) ** 2) / 0.01)[..., None]
    trail_rgb = trail_rgb * (1.0 - 0.18 * rut)
    return rgb * (1 - alpha) + trail_rgb * alpha


def _shade_texture(tile: NDArray[np.float32], colour: tuple[float, float, float], contrast: float,
                   rng: np.random.Generator, centre: NDArray[np.float64] | None = None,
                   radius: float = 1.0, relief: float = 0.0):
    """A shader: ``colour`` modulated by a texture tile (and a dome-shaped relief)."""
    oy, ox = int(rng.integers(0, tile.shape[0])), int(rng.integers(0, tile.shape[1]))
    col = np.asarray(colour, np.float32)

    def shade(region, xx, yy):
        iy = (yy.astype(np.int64) + oy) % tile.shape[0]
        ix = (xx.astype(np.int64) + ox) % tile.shape[1]
        t = tile[iy, ix]
        out = col * (1.0 + contrast * t[..., None])
        if relief and centre is not None:
            d = np.hypot(xx - centre[0] + 0.3 * radius, yy - centre[1] + 0.3 * radius) / radius
            out = out * (1.0 + relief * (0.6 - np.clip(d, 0, 1.6)))[..., None]
        return out
    return shade


def _shade_water(tile: NDArray[np.float32], centre: NDArray[np.float64], radius: float,
                 rng: np.random.Generator, mix: float | None = None):
    """Water: deep colour in the middle, lighter towards the shore (or a fixed ``mix`` of
    deep and shallow, for streams), soft ripples and glints."""
    oy, ox = int(rng.integers(0, tile.shape[0])), int(rng.integers(0, tile.shape[1]))
    deep, shallow = np.array([22, 52, 70], np.float32), np.array([58, 92, 90], np.float32)

    def shade(region, xx, yy):
        iy = (yy.astype(np.int64) + oy) % tile.shape[0]
        ix = (xx.astype(np.int64) + ox) % tile.shape[1]
        t = tile[iy, ix]
        if mix is None:
            d = np.clip(np.hypot(xx - centre[0], yy - centre[1]) / (1.2 * radius), 0, 1)[..., None]
        else:
            d = np.float32(mix)
        col = deep * (1 - d) + shallow * d
        out = col * (1.0 + 0.07 * t[..., None])
        glint = np.clip(t - 2.2, 0, None)[..., None] * 60.0
        return out + glint
    return shade


def _darken(factor: float):
    def shade(region, xx, yy):
        return region * factor
    return shade


def build_static(cfg: SyntheticConfig, shape: tuple[int, int], trail: Trail, coverage: BaseGeometry,
                 rng: np.random.Generator, start_s: float = 0.0
                 ) -> tuple[NDArray[np.float32], NDArray[np.uint8], list[SceneObject], Placer]:
    """Paint the static world: returns (RGB float32 0-255, class mask, objects, placer).
    ``start_s`` is the trail arc length where the UGV starts (kept clear of trail rocks).

    The phases of :class:`WorldBuilder`, in this order (each draws from ``rng``): ground,
    ponds, a stream, barriers, rocks, rocks on the trail, benches, trees (last: tallest)."""
    world = WorldBuilder(cfg, shape, trail, coverage, rng)
    world.ponds()
    world.stream()
    world.barriers()
    world.rocks()
    world.trail_rocks(start_s)
    world.benches()
    world.trees()
    return world.rgb, world.mask, world.objects, world.placer


class WorldBuilder:
    """The static world, painted phase by phase into ``rgb`` (H, W, 3) float32 0-255 and
    ``mask`` (H, W) uint8 class ids, each object also listed in ``objects``; ``placer`` holds
    the footprints taken so far. The constructor paints the ground (:func:`_ground`); each
    phase method places one kind of object (rejection sampling, :meth:`attempt`) and paints
    it with its drop shadow (towards ``SUN``). Object counts scale with ``cfg.density`` and
    the covered area; sizes are drawn in metres and converted with ``cfg.gsd_m``."""

    def __init__(self, cfg: SyntheticConfig, shape: tuple[int, int], trail: Trail,
                 coverage: BaseGeometry, rng: np.random.Generator) -> None:
        self.cfg, self.trail, self.rng = cfg, trail, rng
        self.rgb = _ground(cfg, shape, trail, rng)
        self.mask = np.zeros(shape, np.uint8)
        self.objects: list[SceneObject] = []
        self.placer = Placer(coverage, trail, rng, trail_margin_px=cfg.px(0.8))
        self.area_m2 = coverage.area * cfg.gsd_m ** 2
        self.origin = (0.0, 0.0)
        self._water_tile: NDArray[np.float32] | None = None
        self._rock_tile: NDArray[np.float32] | None = None

    def count(self, per_100m2: float) -> int:
        """A Poisson number of objects at ``per_100m2`` per 100 m² of covered area (times ``density``)."""
        lam = per_100m2 * self.cfg.density * self.area_m2 / 100.0
        return int(self.rng.poisson(lam))

    def attempt(self, make: Callable[[], tuple[BaseGeometry, Any]], n: int, gap_m: float,
                tries: int = 40) -> list[tuple[BaseGeometry, Any]]:
        """Place up to ``n`` footprints from ``make()`` (geometry, payload), each free of the
        trail and ``gap_m`` from everything placed, with ``tries`` draws each; all placed
        before any is painted. Returns the placed (geometry, payload)."""
        out = []
        for _ in range(n):
            for _ in range(tries):
                geom, payload = make()
                if self.placer.free(geom, self.cfg.px(gap_m)):
                    self.placer.take(geom)
                    out.append((geom, payload))
                    break
        return out

    def _add(self, label: str, poly: NDArray[np.float64], shade: Shader | tuple[float, float, float]) -> None:
        """Paint ``poly`` with ``shade`` and its class into the mask; list it as an object."""
        paint(self.rgb, self.mask, self.origin, poly, shade, class_id=CLASSES.id_of(label))
        self.objects.append(SceneObject(label, poly))

    @property
    def water_tile(self) -> NDArray[np.float32]:
        """Unit-std ripples (blurred gravel detail) shared by all water."""
        if self._water_tile is None:
            tile = cv2.GaussianBlur(np.asarray(tx.detail("gravel", 2.0)), (0, 0), 4.0)
            self._water_tile = tile / (tile.std() + 1e-6)
        return self._water_tile

    def ponds(self) -> list[SceneObject]:
        """Water: ponds (1-2, the second with probability 0.6 x density) of radius 2.5-5 m,
        1.5 m apart, each with a muddy rim 0.35 m wide. Returns the ponds placed."""
        cfg, rng, placer = self.cfg, self.rng, self.placer
        n0 = len(self.objects)

        def make_pond() -> tuple[BaseGeometry, float]:
            c = placer.sample_point()
            r = cfg.px(rng.uniform(2.5, 5.0))
            return Polygon(blob(c[0], c[1], r, rng, 0.35, 64)).buffer(0), r
        water_tile = self.water_tile
        n_ponds = int(round((1 + int(rng.random() < 0.6 * cfg.density)) * cfg.pond_factor))
        for geom, _ in self.attempt(make_pond, n_ponds, 1.5):
            poly = _poly_xy(geom)
            rim = _poly_xy(geom.buffer(cfg.px(0.35)))
            paint(self.rgb, None, self.origin, rim, (92, 80, 58), opacity=0.8)
            c = np.asarray(geom.centroid.coords[0])
            self._add("water", poly, _shade_water(water_tile, c, float(np.sqrt(geom.area / np.pi)), rng))
        return self.objects[n0:]

    def stream(self) -> list[SceneObject]:
        """With probability 0.7, a stream beside the trail for 30-55 % of its length (never
        crossing it): 4.5-7 m beyond the trail's edge, wiggling 1.2 m, 0.9-1.6 m wide, with a
        0.3 m rim. Returns the stream placed (if any)."""
        cfg, rng, trail = self.cfg, self.rng, self.trail
        n0 = len(self.objects)

        def make_stream() -> tuple[BaseGeometry, None]:
            side = 1.0 if rng.random() < 0.5 else -1.0
            total = float(trail.s[-1])
            s_lo = rng.uniform(0.0, 0.45) * total
            ss = np.linspace(s_lo, s_lo + rng.uniform(0.3, 0.55) * total, 80)
            ang = trail.tangent_angle(ss)
            normal = np.stack([-np.sin(ang), np.cos(ang)], -1)
            wiggle = cfg.px(1.2) * np.sin(2 * np.pi * ss / rng.uniform(0.3, 0.8) / cfg.width
                                          + rng.uniform(0, 2 * np.pi))
            offset = side * (trail.half_width_px + cfg.px(rng.uniform(4.5, 7.0)) + wiggle)
            line = LineString(trail.at(ss) + normal * offset[:, None]).simplify(0.5)
            return line.buffer(cfg.px(rng.uniform(0.45, 0.8))), None
        if rng.random() < cfg.stream_chance:
            for geom, _ in self.attempt(make_stream, 1, 1.0, tries=10):
                poly = _poly_xy(geom)
                rim = _poly_xy(geom.buffer(cfg.px(0.3)))
                paint(self.rgb, None, self.origin, rim, (92, 80, 58), opacity=0.7)
                self._add("water", poly, _shade_water(self.water_tile, np.zeros(2), 1e9, rng, mix=0.6))
        return self.objects[n0:]

    def barriers(self) -> list[SceneObject]:
        """Barrier: 1-2 straight fence lines 5-11 m long and 0.22 m wide, parallel-ish to the
        trail (30 % across it), striped red and white every 0.5 m. Returns those placed."""
        cfg, rng, placer = self.cfg, self.rng, self.placer
        n0 = len(self.objects)

        def make_barrier() -> tuple[BaseGeometry, tuple[NDArray[np.float64], float, float]]:
            c = placer.sample_point()
            ang = rng.uniform(-0.5, 0.5) + (np.pi / 2 if rng.random() < 0.3 else 0.0)
            length = cfg.px(rng.uniform(5.0, 11.0))
            local = rect(length, cfg.px(0.22))
            return Polygon(transform(local, c[0], c[1], ang)), (c, ang, length)
        n_barriers = int(round((1 + int(rng.random() < 0.5)) * cfg.barrier_factor))
        for geom, (c, ang, _length) in self.attempt(make_barrier, n_barriers, 1.0):
            poly = _poly_xy(geom)
            shadow = poly + SUN * cfg.px(0.5)
            paint(self.rgb, None, self.origin, shadow, _darken(0.6), opacity=0.8)
            d = np.array([np.cos(ang), np.sin(ang)])
            period = cfg.px(0.5)

            def stripes(region, xx, yy, c=c, d=d, period=period):
                u = (xx - c[0]) * d[0] + (yy - c[1]) * d[1]
                red = (np.floor(u / period) % 2 == 0)[..., None]
                return np.where(red, np.float32([200, 40, 35]), np.float32([235, 232, 225]))
            self._add("barrier", poly, stripes)
        return self.objects[n0:]

    def _paint_rock(self, geom: BaseGeometry, c: NDArray[np.float64], r: float) -> None:
        """A grey rock with relief and a drop shadow half its radius long."""
        if self._rock_tile is None:
            self._rock_tile = 0.8 * np.asarray(tx.detail("gravel", 0.25)) + 0.3 * np.asarray(tx.detail("moon", 0.25))
        poly = _poly_xy(geom)
        paint(self.rgb, None, self.origin, poly + SUN * r * 0.5, _darken(0.55), opacity=0.85)
        grey = self.rng.uniform(105, 150)
        self._add("rock", poly,
                  _shade_texture(self._rock_tile, (grey, grey * 0.97, grey * 0.92), 0.22, self.rng, c, r, 0.5))

    def rocks(self) -> list[SceneObject]:
        """Rocks: about one per 100 m², radius 0.25-0.9 m, 0.3 m apart, off the trail, with
        drop shadows and relief. Returns those placed."""
        cfg, rng, placer = self.cfg, self.rng, self.placer
        n0 = len(self.objects)

        def make_rock() -> tuple[BaseGeometry, tuple[NDArray[np.float64], float]]:
            c = placer.sample_point()
            r = cfg.px(rng.uniform(0.25, 0.9))
            return Polygon(blob(c[0], c[1], r, rng, 0.45, 18)).buffer(0), (c, r)
        for geom, (c, r) in self.attempt(make_rock, self.count(1.0 * cfg.rock_factor), 0.3):
            self._paint_rock(geom, c, r)
        return self.objects[n0:]

    def trail_rocks(self, start_s: float = 0.0) -> list[SceneObject]:
        """Rocks on the trail or at its edge (``trail_obstacles_per_100m`` per 100 m of trail,
        radius 0.3-0.7 m, 1 m apart, none within 4 m of ``start_s``, where the UGV starts on a
        clear stretch): the UGV and the people drawing routes must go round. Each is painted
        as soon as it is placed. Returns those placed."""
        cfg, rng, trail = self.cfg, self.rng, self.trail
        n0 = len(self.objects)

        def make_trail_rock() -> tuple[BaseGeometry, tuple[NDArray[np.float64], float]]:
            s = rng.uniform(float(trail.s[0]), float(trail.s[-1]))
            if abs(s - start_s) < cfg.px(4.0):  # the UGV starts on a clear stretch
                s = start_s + np.copysign(cfg.px(4.0), s - start_s)
            ang = float(trail.tangent_angle(s))
            c = trail.at(s) + np.array([-np.sin(ang), np.cos(ang)]) * rng.uniform(-0.8, 0.8) * trail.half_width_px
            r = cfg.px(rng.uniform(0.3, 0.7))
            return Polygon(blob(c[0], c[1], r, rng, 0.4, 18)).buffer(0), (c, r)
        trail_m = float(trail.s[-1]) * cfg.gsd_m
        n_trail = int(rng.poisson(cfg.trail_obstacles_per_100m * cfg.density * trail_m / 100.0))
        for _ in range(n_trail):
            for _ in range(40):
                geom, (c, r) = make_trail_rock()
                if self.placer.free(geom, cfg.px(1.0), on_trail=True):
                    self.placer.take(geom)
                    self._paint_rock(geom, c, r)
                    break
        return self.objects[n0:]

    def benches(self) -> list[SceneObject]:
        """Benches (at least one, 0.12 per 100 m²): wooden planks 1.8 x 0.55 m with shadow,
        0.8 m apart. Returns those placed."""
        cfg, rng, placer = self.cfg, self.rng, self.placer
        n0 = len(self.objects)

        def make_bench() -> tuple[BaseGeometry, tuple[NDArray[np.float64], float]]:
            c = placer.sample_point()
            ang = rng.uniform(0, np.pi)
            return Polygon(transform(rect(cfg.px(1.8), cfg.px(0.55)), c[0], c[1], ang)), (c, ang)
        for geom, (c, ang) in self.attempt(make_bench, max(int(cfg.bench_factor > 0),
                                                                 self.count(0.12 * cfg.bench_factor)), 0.8):
            poly = _poly_xy(geom)
            paint(self.rgb, None, self.origin, poly + SUN * cfg.px(0.6), _darken(0.55), opacity=0.9)
            d = np.array([-np.sin(ang), np.cos(ang)])
            plank = cfg.px(0.55) / 3

            def planks(region, xx, yy, c=c, d=d, plank=plank):
                v = (xx - c[0]) * d[0] + (yy - c[1]) * d[1]
                gap = np.abs(((v / plank) + 0.5) % 1.0 - 0.5) > 0.42
                wood = np.float32([140, 92, 52]) * (1 + 0.12 * np.sin(xx * 0.9 + yy * 0.4))[..., None]
                return np.where(gap[..., None], wood * 0.45, wood)
            self._add("bench", poly, planks)
        return self.objects[n0:]

    def trees(self) -> list[SceneObject]:
        """Trees (0.5 per 100 m², radius 1.4-3.2 m, 0.6 m apart): canopies of overlapping
        discs, shadow first, painted last (they are tallest). Returns those placed."""
        cfg, rng, placer = self.cfg, self.rng, self.placer
        n0 = len(self.objects)
        canopy_tile = tx.detail("grass", 1.4)

        def make_tree() -> tuple[BaseGeometry, tuple[NDArray[np.float64], float]]:
            c = placer.sample_point()
            r = cfg.px(rng.uniform(1.4, 3.2))
            discs = [Point(c).buffer(r * rng.uniform(0.55, 0.75), 16)]
            for _ in range(int(rng.integers(6, 12))):
                a, d = rng.uniform(0, 2 * np.pi), r * rng.uniform(0.35, 0.7)
                discs.append(Point(c[0] + d * np.cos(a), c[1] + d * np.sin(a)).buffer(
                    r * rng.uniform(0.22, 0.42), 12))
            return shapely.union_all(discs).simplify(0.5), (c, r)
        for geom, (c, r) in self.attempt(make_tree, self.count(0.5 * cfg.tree_factor), 0.6):
            poly = _poly_xy(geom)
            paint(self.rgb, None, self.origin, poly + SUN * r * 0.9, _darken(0.5), opacity=0.85)
            g = rng.uniform(0.8, 1.15)
            self._add("tree", poly, _shade_texture(canopy_tile, (34 * g, 64 * g, 28 * g), 0.45, rng, c, r, 0.55))
        return self.objects[n0:]
