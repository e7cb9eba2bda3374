"""Synthetic, MegaDepth-like scenes: a plaza of buildings seen by walking-height cameras.

A scene is built in three steps, each cheap in numpy:

1. Geometry. Box-shaped buildings around a plaza (window grids with recessed panes
   and frames on the façades), a paved ground plane, small box objects (kiosks,
   pedestals) and spherical tree crowns. Their surfaces carry random *texture
   points* with a procedural colour (base colour, smooth variation, floor bands,
   dark panes, light frames) and a detection strength; a fraction of them is
   distinctive enough to be triangulated by SfM (the others are detectable but never
   get a 3D point, like real untriangulated detections). Tree crowns are never
   triangulated.
2. Cameras. Each image looks at a point of a façade or object from 6-60 m at head
   height (a few from above), with varied focal length, image size, roll, exposure,
   white balance and sun direction. Visibility is exact per point: in front, inside
   the frame, facing the camera and not occluded by any box face or tree crown (an
   occluder must be `occlusion_margin` metres in front of the point, so window relief
   does not hide itself). Transient objects (people, cars) are image-space blobs of
   detections that also hide the surface behind them.
3. Detections. Per image the visible texture points and blob detections compete by
   a view-dependent response (strength x incidence x distance x per-view jitter): the
   best `max_keypoints` become the keypoints (projections plus pixel noise), the
   SfM candidates among the best `sfm_features` surface points are the image's SfM
   observations. Points observed in fewer than `min_track_length` images are not in
   the model. Database points are then tied to detections as the reference loader
   ties them (mutual nearest neighbour in pixels, no threshold), and queries get a
   `topk` ranked by co-visibility with overlap in `overlap_range`.

Outliers therefore arise as in real data: database points outside the query's view,
occluded or not detected there, query detections of untriangulated texture, trees and
transients, and pixel noise beyond the ground-truth threshold.

Its length is one generator read top-down: geometry, cameras, detection and the
samples; splitting it would scatter the constants each step shares.
"""
from __future__ import annotations

import collections
import dataclasses
from typing import Optional

import numpy as np

from a2gnn_jax.network import geometry
from a2gnn_jax.config import ConfigError
from a2gnn_jax.data.records import ImageRecord, Sample, Scene
from a2gnn_jax.data.samples import align_database_points, build_sample

FloatRange = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Parameters of a synthetic scene (docs/synthetic.md explains each one).

    Lengths in metres, image sizes in pixels. A `(lo, hi)` pair is a uniform range a
    value is drawn from per scene, building, image or blob.
    """

    # Scene layout.
    num_buildings: int = 4
    plaza_radius: FloatRange = (22.0, 40.0)       # distance of the façades from the centre
    building_width: FloatRange = (14.0, 40.0)
    building_height: FloatRange = (8.0, 25.0)
    building_depth: FloatRange = (8.0, 20.0)
    num_objects: int = 5                          # kiosks, pedestals, fountains (boxes)
    num_trees: int = 3
    skyline_distance: FloatRange = (90.0, 140.0)  # far background (hills, distant roofs)
    # Surface texture points (per square metre) and what SfM makes of them.
    facade_density: float = 10.0
    ground_density: float = 1.5
    object_density: float = 10.0
    tree_density: float = 5.0
    skyline_density: float = 0.15
    window_edge_fraction: float = 0.35            # façade points drawn on window frames
    sfm_fraction: float = 0.8                     # triangulation chance at strength 1.5
    min_track_length: int = 2                     # SfM keeps points observed this often
    min_registered_points: int = 50               # SfM registers images observing this many
    # Cameras.
    num_images: int = 30
    camera_distance: FloatRange = (6.0, 60.0)     # from the point looked at, log-uniform
    camera_height: FloatRange = (1.4, 2.0)
    elevated_camera_prob: float = 0.1             # photo from a balcony / tower
    elevated_height: FloatRange = (4.0, 15.0)
    view_azimuth_deg: float = 55.0                # max angle between view and façade normal
    roll_deg: float = 4.0                         # std of the camera roll
    image_long_side: tuple[int, ...] = (1024, 1200, 1600)
    aspect_ratios: tuple[float, ...] = (4 / 3, 3 / 2)
    portrait_prob: float = 0.2
    focal_factor: FloatRange = (0.8, 1.6)         # focal length / long image side
    # Detections.
    max_keypoints: int = 1024                     # SIFT1024 of the released data
    sfm_features: int = 4096                      # detections available to SfM per image
    pixel_noise: float = 0.7                      # std (px) per axis, truncated at 3 std
    view_jitter: float = 0.35                     # log-std of the per-view response
    transient_fraction: FloatRange = (0.0, 0.1)   # share of keypoints on transient blobs
    occlusion_margin: float = 0.5
    max_depth: float = 150.0
    # Colour.
    exposure: FloatRange = (0.7, 1.3)
    white_balance: float = 0.08                   # std of the per-channel gain
    color_noise: float = 8.0                      # std of a keypoint's colour (0..255)
    # Queries.
    max_queries: int = 30
    topk: int = 10
    min_covis: int = 3
    overlap_range: FloatRange = (0.35, 1.0)

    def __post_init__(self):
        def fail(name, reason):
            raise ConfigError(f"synthetic.{name}={getattr(self, name)!r}: {reason}")

        for name in ("num_buildings", "num_images", "max_keypoints", "sfm_features",
                     "max_queries", "topk", "min_covis", "min_track_length",
                     "min_registered_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                fail(name, "expected an integer >= 1")
        for name in ("num_objects", "num_trees"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                fail(name, "expected an integer >= 0")
        for name in ("facade_density", "ground_density", "object_density", "tree_density",
                     "skyline_density", "pixel_noise", "view_jitter", "white_balance",
                     "color_noise",
                     "occlusion_margin", "view_azimuth_deg", "roll_deg"):
            if not getattr(self, name) >= 0:
                fail(name, "expected a number >= 0")
        if not self.facade_density > 0:
            fail("facade_density", "expected a number > 0")
        for name in ("window_edge_fraction", "sfm_fraction", "elevated_camera_prob",
                     "portrait_prob"):
            if not 0 <= getattr(self, name) <= 1:
                fail(name, "expected a probability in [0, 1]")
        for name in ("plaza_radius", "building_width", "building_height", "building_depth",
                     "skyline_distance", "camera_distance", "camera_height", "elevated_height",
                     "focal_factor",
                     "transient_fraction", "exposure", "overlap_range"):
            value = getattr(self, name)
            if len(value) != 2 or not 0 <= value[0] <= value[1]:
                fail(name, "expected a range (lo, hi) with 0 <= lo <= hi")
        for name in ("plaza_radius", "building_width", "building_height", "building_depth",
                     "camera_distance", "focal_factor", "exposure"):
            if not getattr(self, name)[0] > 0:
                fail(name, "expected a range with lo > 0")
        if self.transient_fraction[1] >= 1:
            fail("transient_fraction", "expected hi < 1")
        if self.overlap_range[1] > 1:
            fail("overlap_range", "an overlap is a fraction: expected hi <= 1")
        if not self.image_long_side or min(self.image_long_side) < 64:
            fail("image_long_side", "expected one or more sizes >= 64 px")
        if not self.aspect_ratios or min(self.aspect_ratios) < 1:
            fail("aspect_ratios", "expected one or more ratios long / short >= 1")
        if self.sfm_features < self.max_keypoints:
            fail("sfm_features", f"expected >= max_keypoints ({self.max_keypoints})")
        if self.min_covis > self.topk:
            fail("min_covis", f"expected <= topk ({self.topk})")
        if self.min_track_length > self.num_images:
            fail("min_track_length", f"expected <= num_images ({self.num_images})")
        if not self.skyline_distance[0] > self.plaza_radius[1] + self.building_depth[1]:
            fail("skyline_distance", "expected lo beyond the buildings "
                 f"(plaza_radius hi + building_depth hi = "
                 f"{self.plaza_radius[1] + self.building_depth[1]})")
        if not self.max_depth > self.camera_distance[1]:
            fail("max_depth", f"expected > camera_distance hi ({self.camera_distance[1]})")


# --------------------------------------------------------------------------- geometry

@dataclasses.dataclass
class _Surfaces:
    """Occluders and texture points of a scene.

    Quads: origin (Q, 3), edge_u (Q, 3), edge_v (Q, 3), normal (Q, 3) outward.
    Spheres (tree crowns): centre (S, 3), radius (S,).
    Points: xyz (P, 3), normal (P, 3), rgb (P, 3) float texture colour 0..255,
    strength (P,), sfm_candidate (P,) bool.
    """

    quad_origin: np.ndarray
    quad_u: np.ndarray
    quad_v: np.ndarray
    quad_normal: np.ndarray
    sphere_centre: np.ndarray
    sphere_radius: np.ndarray
    xyz: np.ndarray
    normal: np.ndarray
    rgb: np.ndarray
    strength: np.ndarray
    sfm_candidate: np.ndarray
    look_targets: np.ndarray       # (T, 3) points cameras look at
    look_normals: np.ndarray       # (T, 3) horizontal outward normal at each target
    look_extent: np.ndarray        # (T, 2) half width and height around each target
    solids: list                   # (centre xy, axis a, axis b, half width, depth) of boxes


_ZUP = np.array([0.0, 0.0, 1.0])

_FACADE_COLOURS = np.array([
    [196, 170, 130], [170, 90, 70], [220, 215, 200], [150, 150, 150],
    [205, 185, 150], [120, 100, 85], [230, 200, 160], [180, 160, 150]], float)


def _box_quads(foot: np.ndarray, axis: np.ndarray, width: float, depth: float,
               height: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Front, right, back, left, roof quads of a box; front centre at `foot` facing `axis`."""
    a = np.array([axis[0], axis[1], 0.0])
    b = np.array([-axis[1], axis[0], 0.0])
    up = _ZUP * height
    left_front = foot - b * width / 2
    right_front = foot + b * width / 2
    return [
        (left_front, b * width, up),                        # front, normal +a
        (right_front, -a * depth, up),                      # right, normal +b
        (right_front - a * depth, -b * width, up),          # back, normal -a
        (left_front - a * depth, a * depth, up),            # left, normal -b
        (left_front + up, b * width, -a * depth),           # roof, normal +z
    ]


def _smooth_noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray,
                  waves: int = 4) -> np.ndarray:
    """Sum of random plane waves with 0.5-6 m wavelengths, in about [-1, 1]."""
    out = np.zeros_like(u)
    for _ in range(waves):
        wavelength = rng.uniform(0.5, 6.0)
        angle = rng.uniform(0, 2 * np.pi)
        phase = rng.uniform(0, 2 * np.pi)
        out += np.sin(2 * np.pi / wavelength * (np.cos(angle) * u + np.sin(angle) * v) + phase)
    return out / np.sqrt(waves / 2)


def _tile_hash(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer tile (i, j)."""
    x = np.sin(i * 12.9898 + j * 78.233) * 43758.5453
    return x - np.floor(x)


def _facade_points(rng, origin, edge_u, edge_v, normal, density, config, windows, base):
    """Texture points of one façade quad: uniform plus window-frame points, with colour."""
    width, height = np.linalg.norm(edge_u), np.linalg.norm(edge_v)
    count = rng.poisson(density * width * height)
    if count == 0:
        return None
    u = rng.uniform(0, width, count)
    v = rng.uniform(0, height, count)
    spacing_u, spacing_v = rng.uniform(3.0, 5.0), rng.uniform(3.0, 4.2)
    half_u, half_v = 0.22 * spacing_u, 0.28 * spacing_v
    offset_u = rng.uniform(0, spacing_u)
    if windows:
        # Window frames: points on the rectangle borders of random window cells.
        on_edge = rng.random(count) < config.window_edge_fraction
        cell_u = np.floor(rng.uniform(0, width / spacing_u, count)) * spacing_u + offset_u
        cell_v = np.floor(rng.uniform(1, height / spacing_v, count)) * spacing_v
        side = rng.integers(0, 4, count)
        along = rng.uniform(-1, 1, count)
        du = np.where(side < 2, along * half_u, np.where(side == 2, -half_u, half_u))
        dv = np.where(side < 2, np.where(side == 0, -half_v, half_v), along * half_v)
        edge_u_pos = cell_u + spacing_u / 2 + du + rng.normal(0, 0.04, count)
        edge_v_pos = cell_v + spacing_v / 2 + dv + rng.normal(0, 0.04, count)
        u = np.where(on_edge, edge_u_pos, u)
        v = np.where(on_edge, edge_v_pos, v)
        keep = (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
        u, v = u[keep], v[keep]
    # Position inside the window grid: distance to the nearest pane border.
    du_cell = np.abs(np.mod(u - offset_u, spacing_u) - spacing_u / 2)
    dv_cell = np.abs(np.mod(v, spacing_v) - spacing_v / 2)
    in_grid = windows & (v >= spacing_v)
    pane = in_grid & (du_cell < half_u) & (dv_cell < half_v)
    border = np.minimum(np.abs(du_cell - half_u), np.abs(dv_cell - half_v))
    frame = in_grid & (du_cell < half_u + 0.12) & (dv_cell < half_v + 0.12) & (border < 0.12)
    band = np.mod(v, spacing_v) < 0.3
    shade = 1 + 0.12 * _smooth_noise(rng, u, v) + rng.normal(0, 0.04, len(u))
    rgb = base[None] * shade[:, None] * np.where(band, 0.82, 1.0)[:, None]
    glass = np.array([60.0, 70.0, 80.0]) * (1 + 0.3 * _smooth_noise(rng, u, v))[:, None]
    rgb = np.where(pane[:, None] & ~frame[:, None], glass, rgb)
    frame_rgb = base * rng.uniform(0.5, 1.3) if rng.random() < 0.6 else rng.uniform(180, 235, 3)
    rgb = np.where(frame[:, None], frame_rgb[None] * shade[:, None], rgb)
    strength = rng.lognormal(0, 0.6, len(u)) * np.where(frame, 1.6, 1.0) * np.where(band, 1.3, 1.0)
    recess = np.where(pane & ~frame, 0.25, 0.0)
    xyz = (origin[None] + (u / width)[:, None] * edge_u[None] + (v / height)[:, None] * edge_v[None]
           - recess[:, None] * normal[None])
    return xyz, rgb, strength


def _build_surfaces(config: SyntheticConfig, rng: np.random.Generator) -> _Surfaces:
    quads, quad_textures = [], []      # texture: (kind, density, params)
    solids = []
    targets, target_normals, target_extent = [], [], []

    start = rng.uniform(0, 2 * np.pi)
    for i in range(config.num_buildings):
        azimuth = start + 2 * np.pi * i / config.num_buildings + rng.normal(0, 0.15)
        radius = rng.uniform(*config.plaza_radius)
        outward = -np.array([np.cos(azimuth), np.sin(azimuth)])    # façade faces the centre
        foot = np.array([np.cos(azimuth), np.sin(azimuth), 0.0]) * radius
        width = rng.uniform(*config.building_width)
        height = rng.uniform(*config.building_height)
        depth = rng.uniform(*config.building_depth)
        base = _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))] * rng.uniform(0.85, 1.1, 3)
        side_windows = rng.random() < 0.5
        for face, quad in enumerate(_box_quads(foot, outward, width, depth, height)):
            density = config.facade_density * (1.0, 0.6, 0.0, 0.6, 0.15)[face]
            windows = face == 0 or (face in (1, 3) and side_windows)
            quads.append(quad)
            quad_textures.append(("facade", density, windows, base))
        solids.append((foot[:2], outward, width, depth))
        targets.append(foot + _ZUP * height * 0.45)
        target_normals.append(np.array([outward[0], outward[1], 0.0]))
        target_extent.append((width * 0.4, height * 0.35))

    for _ in range(config.num_objects):
        centre = rng.uniform(-0.55, 0.55, 2) * config.plaza_radius[0]
        angle = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(angle), np.sin(angle)])
        width, depth, height = rng.uniform(1.0, 5.0), rng.uniform(1.0, 5.0), rng.uniform(1.0, 5.0)
        foot = np.array([centre[0], centre[1], 0.0]) + np.array([axis[0], axis[1], 0]) * depth / 2
        base = rng.uniform(40, 220, 3)
        for face, quad in enumerate(_box_quads(foot, axis, width, depth, height)):
            quads.append(quad)
            quad_textures.append(("object", config.object_density, False, base))
        solids.append((foot[:2], axis, width, depth))
        targets.append(np.array([centre[0], centre[1], height * 0.6]))
        target_normals.append(np.array([axis[0], axis[1], 0.0]))
        target_extent.append((width * 0.5, height * 0.4))

    spheres = []
    for _ in range(config.num_trees):
        centre_xy = rng.uniform(-0.7, 0.7, 2) * config.plaza_radius[0]
        crown = rng.uniform(1.8, 3.5)
        height = crown + rng.uniform(1.5, 3.0)
        spheres.append((np.array([centre_xy[0], centre_xy[1], height]), crown))

    xyz, rgb, strength, normals, candidate = [], [], [], [], []

    def add(points, colours, strengths, normal, sfm_scale):
        xyz.append(points)
        rgb.append(colours)
        strength.append(strengths)
        normals.append(np.broadcast_to(normal, points.shape).copy())
        chance = np.clip(config.sfm_fraction * sfm_scale * strengths / 1.5, 0, 0.95)
        candidate.append(rng.random(len(points)) < chance)

    for (origin, edge_u, edge_v), (kind, density, windows, base) in zip(quads, quad_textures):
        normal = np.cross(edge_u, edge_v)
        normal /= np.linalg.norm(normal)
        if density <= 0:
            continue
        if kind == "facade":
            made = _facade_points(rng, origin, edge_u, edge_v, normal, density, config,
                                  windows, base)
        else:
            area = np.linalg.norm(edge_u) * np.linalg.norm(edge_v)
            count = rng.poisson(density * area)
            s, r = rng.random(count), rng.random(count)
            noise = _smooth_noise(rng, s * np.linalg.norm(edge_u), r * np.linalg.norm(edge_v))
            made = (origin + s[:, None] * edge_u + r[:, None] * edge_v,
                    base[None] * (1 + 0.2 * noise)[:, None], rng.lognormal(0, 0.6, count))
        if made is not None and len(made[0]):
            add(*made, normal, 1.0)

    # Ground: paving tiles with per-tile brightness, out to beyond the façades.
    extent = config.plaza_radius[1] + config.building_depth[1]
    count = rng.poisson(config.ground_density * (2 * extent) ** 2)
    ground = np.column_stack([rng.uniform(-extent, extent, (count, 2)), np.zeros(count)])
    tile = 0.5 * rng.uniform(0.6, 2.0)
    brightness = 0.75 + 0.5 * _tile_hash(np.floor(ground[:, 0] / tile),
                                         np.floor(ground[:, 1] / tile))
    paving = rng.uniform(110, 190) * rng.uniform(0.9, 1.1, 3)
    add(ground, paving[None] * brightness[:, None] * (1 + 0.1 * _smooth_noise(
        rng, ground[:, 0], ground[:, 1]))[:, None], rng.lognormal(0, 0.6, count), _ZUP, 0.6)

    # Skyline: a ring of far texture (distant roofs, hills) facing the plaza, rarely
    # triangulated, so it mostly gives detections without a 3D point.
    low, high = config.skyline_distance
    count = rng.poisson(config.skyline_density * 2 * np.pi * high * 25.0)
    angle = rng.uniform(0, 2 * np.pi, count)
    ring = rng.uniform(low, high, count)
    rise = 25.0 * rng.random(count) ** 2 * (1 + 0.5 * np.sin(3 * angle + rng.uniform(0, 6)))
    skyline = np.column_stack([ring * np.cos(angle), ring * np.sin(angle), rise])
    inward = -np.column_stack([np.cos(angle), np.sin(angle), np.zeros(count)])
    tint = rng.uniform(80, 170, 3)
    add(skyline, tint[None] * (1 + 0.25 * _smooth_noise(rng, angle * high / 10, rise))[:, None],
        rng.lognormal(0, 0.6, count) * 0.8, inward, 0.25)

    for centre, crown in spheres:
        count = rng.poisson(config.tree_density * 4 * np.pi * crown ** 2)
        direction = rng.normal(size=(count, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        leaves = np.array([60.0, 110.0, 50.0]) * rng.uniform(0.6, 1.3, (count, 1))
        xyz.append(centre + direction * crown)
        rgb.append(leaves)
        strength.append(rng.lognormal(0, 0.6, count))
        normals.append(direction)
        candidate.append(np.zeros(count, bool))           # foliage is never triangulated

    origin, edge_u, edge_v = (np.array([q[i] for q in quads]) for i in range(3))
    quad_normal = np.cross(edge_u, edge_v)
    quad_normal /= np.linalg.norm(quad_normal, axis=1, keepdims=True)
    return _Surfaces(
        quad_origin=origin, quad_u=edge_u, quad_v=edge_v, quad_normal=quad_normal,
        sphere_centre=np.array([s[0] for s in spheres]).reshape(-1, 3),
        sphere_radius=np.array([s[1] for s in spheres], float),
        xyz=np.concatenate(xyz), normal=np.concatenate(normals),
        rgb=np.concatenate(rgb), strength=np.concatenate(strength),
        sfm_candidate=np.concatenate(candidate),
        look_targets=np.array(targets), look_normals=np.array(target_normals),
        look_extent=np.array(target_extent), solids=solids)


# ---------------------------------------------------------------------------- cameras

@dataclasses.dataclass
class _Camera:
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    centre: np.ndarray
    width: int
    height: int
    gain: np.ndarray        # (3,) exposure x white balance
    sun: np.ndarray         # (3,) unit vector towards the sun
    ambient: float


def _inside_solid(point: np.ndarray, surfaces: _Surfaces, clearance: float = 1.0) -> bool:
    for foot, axis, width, depth in surfaces.solids:
        rel = point[:2] - foot
        along = rel @ axis                       # > 0 in front of the front face
        across = rel @ np.array([-axis[1], axis[0]])
        if -depth - clearance < along < clearance and abs(across) < width / 2 + clearance:
            return True
    for centre, radius in zip(surfaces.sphere_centre, surfaces.sphere_radius):
        if np.linalg.norm(point[:2] - centre[:2]) < radius + clearance:
            return True
    return False


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation (x right, y down, z forward) looking from centre at target."""
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, _ZUP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ rotation


def _make_camera(config: SyntheticConfig, surfaces: _Surfaces,
                 rng: np.random.Generator) -> _Camera:
    for _ in range(100):
        target_index = rng.integers(len(surfaces.look_targets))
        half_w, half_h = surfaces.look_extent[target_index]
        normal = surfaces.look_normals[target_index]
        lateral = np.cross(_ZUP, normal)
        target = (surfaces.look_targets[target_index] + lateral * rng.uniform(-half_w, half_w)
                  + _ZUP * rng.uniform(-half_h, half_h))
        target[2] = max(target[2], 0.5)
        azimuth = np.deg2rad(rng.uniform(-config.view_azimuth_deg, config.view_azimuth_deg))
        direction = np.cos(azimuth) * normal + np.sin(azimuth) * lateral
        distance = np.exp(rng.uniform(*np.log(config.camera_distance)))
        centre = target + direction * distance
        elevated = rng.random() < config.elevated_camera_prob
        centre[2] = rng.uniform(*(config.elevated_height if elevated else config.camera_height))
        # Photos are taken from the plaza, with the target in sight.
        if (np.linalg.norm(centre[:2]) < config.plaza_radius[1]
                and not _inside_solid(centre, surfaces)
                and not _occluded(centre, target[None], surfaces, config.occlusion_margin)[0]):
            break
    else:
        raise RuntimeError("synthetic scene: found no free camera position with its target in "
                           "sight in 100 tries; the plaza is too crowded for these settings")
    long_side = int(rng.choice(config.image_long_side))
    short_side = int(round(long_side / float(rng.choice(config.aspect_ratios))))
    width, height = ((short_side, long_side) if rng.random() < config.portrait_prob
                     else (long_side, short_side))
    focal = rng.uniform(*config.focal_factor) * long_side
    cx = width / 2 + rng.normal(0, 0.01 * width)
    cy = height / 2 + rng.normal(0, 0.01 * height)
    K = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1.0]])
    look = target + rng.normal(0, 0.05 * distance, 3)
    R = _look_at(centre, look, np.deg2rad(rng.normal(0, config.roll_deg)))
    sun = np.array([*rng.normal(size=2), rng.uniform(0.2, 1.0)])
    overcast = rng.random() < 0.3
    gain = rng.uniform(*config.exposure) * (1 + rng.normal(0, config.white_balance, 3))
    return _Camera(K=K, R=R, t=-R @ centre, centre=centre, width=width, height=height,
                   gain=np.clip(gain, 0.05, None), sun=sun / np.linalg.norm(sun),
                   ambient=1.0 if overcast else rng.uniform(0.5, 0.8))


def _occluded(centre: np.ndarray, xyz: np.ndarray, surfaces: _Surfaces, margin: float,
              camera: Optional[_Camera] = None, pixels: Optional[np.ndarray] = None
              ) -> np.ndarray:
    """(n,) bool: a box face or tree crown lies on the segment centre -> point (n, 3).

    Only hits at least `margin` metres in front of the point count, so a point is never
    hidden by its own surface (or the wall around its recessed window pane). With the
    camera and the points' pixels (n, 2), quads are first culled by their pixel box.
    """
    ray = xyz - centre
    length = np.linalg.norm(ray, axis=1)
    limit = 1 - margin / np.maximum(length, 1e-9)
    hidden = np.zeros(len(xyz), bool)
    plane_offset = np.einsum("qi,qi->q", surfaces.quad_origin, surfaces.quad_normal)
    corners = np.stack([surfaces.quad_origin, surfaces.quad_origin + surfaces.quad_u,
                        surfaces.quad_origin + surfaces.quad_v,
                        surfaces.quad_origin + surfaces.quad_u + surfaces.quad_v], 1)
    if camera is not None:
        corner_pix, corner_depth = geometry.pixels_and_depth(corners.reshape(-1, 3), camera.K,
                                                             camera.R, camera.t)
        corner_pix = corner_pix.reshape(-1, 4, 2)
        corner_depth = corner_depth.reshape(-1, 4)
    point_side = xyz @ surfaces.quad_normal.T - plane_offset                    # (n, Q)
    for q in range(len(plane_offset)):
        if camera is not None and np.all(corner_depth[q] <= 0):
            continue                                  # entirely behind the camera
        normal = surfaces.quad_normal[q]
        cam_side = normal @ centre - plane_offset[q]
        # A segment can only hit a quad whose plane separates the camera from the point.
        candidate = (point_side[:, q] > 0) != (cam_side > 0)
        if camera is not None and np.all(corner_depth[q] > 0):   # the hit is in its pixel box
            low, high = corner_pix[q].min(0), corner_pix[q].max(0)
            candidate &= np.all((pixels >= low) & (pixels <= high), axis=1)
        rows = np.nonzero(candidate & ~hidden)[0]
        if len(rows) == 0:
            continue
        s = -cam_side / (ray[rows] @ normal)
        hit = centre + s[:, None] * ray[rows] - surfaces.quad_origin[q]
        a = hit @ surfaces.quad_u[q] / (surfaces.quad_u[q] @ surfaces.quad_u[q])
        b = hit @ surfaces.quad_v[q] / (surfaces.quad_v[q] @ surfaces.quad_v[q])
        blocked = (s > 0) & (s < limit[rows]) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        hidden[rows[blocked]] = True
    for sphere_centre, radius in zip(surfaces.sphere_centre, surfaces.sphere_radius):
        offset = centre - sphere_centre
        along = ray @ offset
        sq_len = length ** 2
        disc = along ** 2 - sq_len * (offset @ offset - radius ** 2)
        root = np.sqrt(np.maximum(disc, 0))
        enter = (-along - root) / np.maximum(sq_len, 1e-12)
        hidden |= (disc > 0) & (enter > 0) & (enter < limit)
    return hidden


# ------------------------------------------------------------------------- detections

@dataclasses.dataclass
class _View:
    """What one image sees: surface point indices with their response and pixels."""

    visible: np.ndarray      # (v,) indices into the surface points
    pixels: np.ndarray       # (v, 2) exact projections
    response: np.ndarray     # (v,)
    shading: np.ndarray      # (v,) illumination factor of each visible point


def _observe(config: SyntheticConfig, surfaces: _Surfaces, camera: _Camera,
             blobs: list, rng: np.random.Generator) -> _View:
    # Cheap tests first (depth, facing), then projection and occlusion of the survivors.
    depth = surfaces.xyz @ camera.R[2] + camera.t[2]
    index = np.nonzero((depth > 0.5) & (depth < config.max_depth))[0]
    to_camera = camera.centre - surfaces.xyz[index]
    facing = np.einsum("ij,ij->i", surfaces.normal[index], to_camera)
    keep = facing > 0
    index, to_camera, facing = index[keep], to_camera[keep], facing[keep]
    pixels, _ = geometry.pixels_and_depth(surfaces.xyz[index], camera.K, camera.R, camera.t)
    keep = ((pixels[:, 0] >= 0) & (pixels[:, 0] <= camera.width - 1)
            & (pixels[:, 1] >= 0) & (pixels[:, 1] <= camera.height - 1))
    for centre, radius, _, _ in blobs:               # transients hide what is behind them
        keep &= ((pixels - centre) ** 2).sum(1) > (0.6 * radius) ** 2
    index, to_camera, facing, pixels = index[keep], to_camera[keep], facing[keep], pixels[keep]
    keep = ~_occluded(camera.centre, surfaces.xyz[index], surfaces, config.occlusion_margin,
                      camera, pixels)
    index, to_camera, facing, pixels = index[keep], to_camera[keep], facing[keep], pixels[keep]
    distance = np.linalg.norm(to_camera, axis=1)
    incidence = facing / distance
    response = (surfaces.strength[index] * np.sqrt(incidence)
                / (1 + (depth[index] / 50.0) ** 2)
                * rng.lognormal(0, config.view_jitter, len(index)))
    lit = np.clip(surfaces.normal[index] @ camera.sun, 0, None)
    shading = 1.1 * (camera.ambient + (1 - camera.ambient) * lit)
    return _View(visible=index, pixels=pixels, response=response, shading=shading)


def _transient_blobs(config: SyntheticConfig, camera: _Camera, rng: np.random.Generator) -> list:
    """Image-space blobs of transient objects: (centre (2,), radius, count, colour (3,))."""
    total = int(round(rng.uniform(*config.transient_fraction) * config.max_keypoints))
    if total == 0:
        return []
    num = 1 + rng.poisson(1.5)
    shares = rng.dirichlet(np.ones(num)) * total
    long_side = max(camera.width, camera.height)
    blobs = []
    for share in shares:
        centre = np.array([rng.uniform(0.05, 0.95) * camera.width,
                           rng.uniform(0.45, 0.95) * camera.height])
        blobs.append((centre, rng.uniform(0.02, 0.1) * long_side, int(round(share)),
                      rng.uniform(20, 235, 3)))
    return blobs


def _render(colour: np.ndarray, camera: _Camera, shading: np.ndarray,
            rng: np.random.Generator, noise: float) -> np.ndarray:
    """uint8 pixel colours of surface points under this image's illumination."""
    lit = colour * camera.gain[None] * shading[:, None]
    return np.clip(np.round(lit + rng.normal(0, noise, lit.shape)), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------ scene

@dataclasses.dataclass
class SyntheticScene:
    """A generated scene with the truth behind its detections.

    Attributes:
      scene: the `Scene` a real source would produce.
      keypoint_point_ids: image_id -> (n,) int64, for each keypoint of the image the id
        of the scene point it is a noisy detection of, or -1 (no 3D point: untriangulated
        texture, foliage, transient).
      keypoint_depth: image_id -> (n,) float64 camera depth of the detected surface (NaN
        for transients).
      noise_bound_px: the pixel noise is truncated at this radius.
    """

    scene: Scene
    keypoint_point_ids: dict[int, np.ndarray]
    keypoint_depth: dict[int, np.ndarray]
    noise_bound_px: float


def generate_scene(config: SyntheticConfig, seed: int,
                   name: Optional[str] = None) -> SyntheticScene:
    """Builds one scene (deterministic in `seed`); see the module docstring."""
    rng = np.random.default_rng(seed)
    surfaces = _build_surfaces(config, rng)
    cameras = [_make_camera(config, surfaces, rng) for _ in range(config.num_images)]
    blobs = [_transient_blobs(config, camera, rng) for camera in cameras]
    views = [_observe(config, surfaces, camera, blob, rng)
             for camera, blob in zip(cameras, blobs)]

    # SfM observations: triangulable points among the best `sfm_features` detections.
    observed = []
    for view in views:
        ranked = view.visible[np.argsort(-view.response, kind="stable")][:config.sfm_features]
        observed.append(np.sort(ranked[surfaces.sfm_candidate[ranked]]))
    # SfM keeps points seen by `min_track_length` registered images and registers images
    # observing `min_registered_points`; iterate since each rule feeds the other.
    num_points = len(surfaces.xyz)
    registered = np.ones(len(views), bool)
    in_model = np.ones(num_points, bool)
    for _ in range(10):
        track = np.zeros(num_points, np.int64)
        for obs, keep in zip(observed, registered):
            track[obs] += keep
        in_model = track >= config.min_track_length
        counts = np.array([in_model[obs].sum() for obs in observed])
        if np.array_equal(counts >= config.min_registered_points, registered):
            break
        registered = counts >= config.min_registered_points
    observed = [obs[in_model[obs]] for obs in observed]
    model_rows = np.nonzero(in_model)[0]
    # Sparse increasing ids, as COLMAP's after filtering.
    point_ids = np.sort(rng.choice(10 * max(len(model_rows), 1), len(model_rows),
                                   replace=False)).astype(np.int64) + 1
    id_of_row = np.full(num_points, -1, np.int64)
    id_of_row[model_rows] = point_ids

    images, keypoint_ids, keypoint_depths = {}, {}, {}
    colour_sum = np.zeros((num_points, 3))
    colour_count = np.zeros(num_points)
    bound = 3 * config.pixel_noise
    for image_index, (camera, view, blob, obs) in enumerate(zip(cameras, views, blobs, observed)):
        if not registered[image_index]:
            continue
        image_id = image_index + 1
        # Keypoints: the strongest surface detections and transient detections.
        blob_pix, blob_rgb, blob_resp = [], [], []
        for centre, radius, count, colour in blob:
            pix = centre + rng.normal(0, radius / 2, (count, 2))
            pix = np.clip(pix, 0, [camera.width - 1, camera.height - 1])
            blob_pix.append(pix)
            blob_rgb.append(colour * (1 + 0.15 * rng.normal(size=(count, 1))))
            blob_resp.append(rng.lognormal(0, 0.6, count) * 0.6)
        n_surface = len(view.visible)
        response = np.concatenate([view.response, *blob_resp])
        chosen = np.argsort(-response, kind="stable")[:config.max_keypoints]
        surface_pick = chosen[chosen < n_surface]
        blob_pick = chosen[chosen >= n_surface] - n_surface
        rows = view.visible[surface_pick]
        noise = rng.normal(0, config.pixel_noise, (len(rows), 2))
        norm = np.linalg.norm(noise, axis=1, keepdims=True)
        noise *= np.minimum(1, bound / np.maximum(norm, 1e-12))
        surface_pix = np.clip(view.pixels[surface_pick] + noise, 0,
                              [camera.width - 1, camera.height - 1])
        surface_rgb = _render(surfaces.rgb[rows], camera, view.shading[surface_pick], rng,
                              config.color_noise)
        all_blob_pix = np.concatenate(blob_pix) if blob_pix else np.zeros((0, 2))
        all_blob_rgb = np.concatenate(blob_rgb) if blob_rgb else np.zeros((0, 3))
        transient_rgb = _render(all_blob_rgb[blob_pick], camera,
                                np.ones(len(blob_pick)), rng, config.color_noise)
        keypoints = np.concatenate([surface_pix, all_blob_pix[blob_pick]])
        colors = np.concatenate([surface_rgb, transient_rgb])
        truth = np.concatenate([id_of_row[rows], np.full(len(blob_pick), -1, np.int64)])
        depth = np.concatenate([(surfaces.xyz[rows] @ camera.R[2] + camera.t[2]),
                                np.full(len(blob_pick), np.nan)])
        # Unique keypoints in lexicographic (x, y) order, as the reference loader leaves them.
        _, first = np.unique(keypoints, axis=0, return_index=True)
        order = first[np.lexsort((keypoints[first, 1], keypoints[first, 0]))]
        keypoints, colors = keypoints[order], colors[order]
        truth, depth = truth[order], depth[order]

        # COLMAP colour of a point: the mean of its observations' pixel colours.
        position = np.searchsorted(view.visible, obs)
        obs_rgb = _render(surfaces.rgb[obs], camera, view.shading[position], rng,
                          config.color_noise)
        colour_sum[obs] += obs_rgb
        colour_count[obs] += 1

        # Tie the observed points to detections: mutual NN in pixels, in front only.
        tied_keypoint, tied_row = align_database_points(keypoints, camera.K, camera.R,
                                                        camera.t, surfaces.xyz[obs])
        images[image_id] = ImageRecord(
            image_id=image_id, name=f"{image_id:04d}.jpg", K=camera.K, R=camera.R,
            t=camera.t, width=camera.width, height=camera.height, keypoints=keypoints,
            colors=colors, point_ids=id_of_row[obs[tied_row]],
            point_keypoint_index=tied_keypoint, observed_point_ids=id_of_row[obs])
        keypoint_ids[image_id] = truth
        keypoint_depths[image_id] = depth

    point_rgb = np.clip(np.round(colour_sum[model_rows] / colour_count[model_rows, None]),
                        0, 255).astype(np.uint8)
    query_ids = _choose_queries(config, images, rng)
    scene = Scene(name=name or f"synthetic_{seed}", point_ids=point_ids,
                  point_xyz=surfaces.xyz[model_rows], point_rgb=point_rgb,
                  images=images, query_ids=query_ids)
    return SyntheticScene(scene=scene, keypoint_point_ids=keypoint_ids,
                          keypoint_depth=keypoint_depths, noise_bound_px=bound)


def _choose_queries(config: SyntheticConfig, images: dict[int, ImageRecord],
                    rng: np.random.Generator) -> list[int]:
    """Sets `topk` (co-visibility ranking) of the images that qualify as queries.

    As the released MegaDepth preprocessing: a database view qualifies when it shares
    `overlap_range` of the query's observed points; a query needs `min_covis` of them.
    """
    ids = sorted(images)
    if not ids:
        return []
    all_points = np.unique(np.concatenate([images[i].observed_point_ids for i in ids]))
    seen = np.zeros((len(ids), len(all_points)), np.int32)
    for row, image_id in enumerate(ids):
        seen[row, np.searchsorted(all_points, images[image_id].observed_point_ids)] = 1
    shared = seen @ seen.T
    counts = np.diag(shared)
    eligible = []
    for row, image_id in enumerate(ids):
        if counts[row] == 0:
            continue
        overlap = shared[row] / counts[row]
        good = [(-shared[row, col], ids[col]) for col in range(len(ids))
                if col != row and config.overlap_range[0] <= overlap[col] <= config.overlap_range[1]
                and shared[row, col] > 0]
        if len(good) >= config.min_covis:
            eligible.append((image_id, np.array([i for _, i in sorted(good)][:config.topk],
                                                np.int64)))
    picked = sorted(rng.permutation(len(eligible))[:config.max_queries].tolist())
    for position in picked:
        image_id, topk = eligible[position]
        images[image_id].topk = topk
    return [eligible[position][0] for position in picked]


def make_scene(config: SyntheticConfig, seed: int) -> Scene:
    """A synthetic `Scene` (deterministic in `seed`); `generate_scene` adds the truth."""
    return generate_scene(config, seed).scene


# ----------------------------------------------------------------------------- source

_MODES = {"train": 0, "eval": 1}


class SyntheticSource:
    """An indexable set of samples drawn from cached synthetic scenes.

    Sample `index` is query `index % queries_per_scene` of scene `index //
    queries_per_scene` (default 16: default scenes have 17-30 queries; a scene with fewer
    repeats its queries); scenes of the two modes never coincide. Defaults per mode follow the reference protocol: "train" = outlier rate
    0.5 exactly, 100..1024 points, shuffled; "eval" = all keypoints, 10..1024 points.
    """

    def __init__(self, config: SyntheticConfig, num_samples: int, seed: int,
                 mode: str = "train", topk: int = 1, merge: str = "before",
                 npts: Optional[tuple[int, int]] = None,
                 outlier_rate: Optional[tuple[float, float]] = None,
                 inls2d_thres: float = 0.001, queries_per_scene: Optional[int] = None,
                 cache_size: int = 32):
        if mode not in _MODES:
            raise ConfigError(f"SyntheticSource: mode={mode!r}: expected 'train' or 'eval'")
        if num_samples < 1:
            raise ConfigError(f"SyntheticSource: num_samples={num_samples!r}: expected >= 1")
        if cache_size < 1:
            raise ConfigError(f"SyntheticSource: cache_size={cache_size!r}: expected >= 1")
        self.config = config
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.mode = mode
        self.topk = topk
        self.merge = merge
        training = mode == "train"
        self.npts = tuple(npts) if npts is not None else ((100, 1024) if training else (10, 1024))
        self.outlier_rate = (tuple(outlier_rate) if outlier_rate is not None
                             else ((0.5, 0.5) if training else (0.0, 1.0)))
        self.inls2d_thres = inls2d_thres
        self.queries_per_scene = int(queries_per_scene or min(16, config.max_queries))
        if self.queries_per_scene < 1:
            raise ConfigError(f"SyntheticSource: queries_per_scene={queries_per_scene!r}: "
                              "expected >= 1")
        self._cache: collections.OrderedDict[int, Scene] = collections.OrderedDict()
        self._cache_size = cache_size

    def __len__(self) -> int:
        return self.num_samples

    def scene(self, scene_index: int) -> Scene:
        """Scene `scene_index` (cached, least recently used dropped first)."""
        if scene_index in self._cache:
            self._cache.move_to_end(scene_index)
            return self._cache[scene_index]
        for attempt in range(20):
            seed = np.random.SeedSequence([self.seed, _MODES[self.mode], scene_index, attempt])
            scene_seed = int(seed.generate_state(1)[0])
            scene = make_scene(self.config, scene_seed)
            if scene.query_ids:
                break
        else:
            raise RuntimeError(f"synthetic {self.mode} scene {scene_index}: no image qualifies "
                               "as a query in 20 tries; relax overlap_range / min_covis")
        scene.name = f"synthetic_{self.mode}_{self.seed}_{scene_index}"
        self._cache[scene_index] = scene
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return scene

    def query_of(self, index: int) -> tuple[Scene, int]:
        """The scene and query image id of sample `index`."""
        if not 0 <= index < self.num_samples:
            raise IndexError(f"synthetic sample {index} out of range 0..{self.num_samples - 1}")
        scene = self.scene(index // self.queries_per_scene)
        slot = index % self.queries_per_scene
        return scene, scene.query_ids[slot % len(scene.query_ids)]

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        """Sample `index`; without `rng` its subsampling is seeded by (seed, mode, index)."""
        scene, query_id = self.query_of(index)
        if rng is None:
            rng = np.random.default_rng([self.seed, _MODES[self.mode], index])
        return build_sample(scene, query_id, topk=self.topk, merge=self.merge, npts=self.npts,
                            outlier_rate=self.outlier_rate, inls2d_thres=self.inls2d_thres,
                            rng=rng, shuffle=self.mode == "train")
