"""Drawing of the manipulator as an RGB image, with NumPy only.

`draw` paints the three linear guides, the sliders, the flexible links (their
deflection w(x) exaggerated perpendicular to the link) and the platform, in a square
image centred on the workspace. Links that an environment does not simulate are drawn
straight, in grey.
"""

from __future__ import annotations

import math

import numpy as np

from flexjax.modes import mode_roots, shape
from flexjax.params import PlantParams

__all__ = ["LinkShapes", "draw", "DEFAULT_EXAGGERATION"]

DEFAULT_EXAGGERATION = 150.0  # uncontrolled paper circle: ≤ 0.14 mm → ≤ 21 mm on screen
_POINTS = 24  # samples along each link

_BACKGROUND = (250, 250, 247)
_GUIDE = (150, 150, 160)
_SLIDER = (40, 90, 170)
_LINK = (200, 70, 40)
_RIGID = (170, 170, 170)
_PLATFORM = (40, 140, 80)
_PATCH = (230, 180, 40)


class LinkShapes:
    """Mode shapes Y_j(x) sampled along a link, to turn modal coordinates into w(x)."""

    def __init__(self, plant: PlantParams, points: int = _POINTS):
        theta = mode_roots(plant.modal)
        self.x = np.linspace(0.0, plant.link.length, points)  # (n,)
        self.y = shape(theta, self.x, plant.link)  # (n, r)
        self.patches = np.asarray(plant.patches.centers)

    def deflection(self, q: np.ndarray) -> np.ndarray:
        """w (3, n) along each link from q (3, r), m."""
        return np.asarray(q) @ self.y.T


def _disc(image: np.ndarray, xy: np.ndarray, radius: float, color) -> None:
    """Stamp filled discs of `radius` px at the points xy (n, 2) (pixel coordinates)."""
    h, w, _ = image.shape
    r = max(radius, 0.5)
    span = int(math.ceil(r))
    offsets = np.arange(-span, span + 1)
    dx, dy = np.meshgrid(offsets, offsets)
    keep = dx**2 + dy**2 <= r * r
    dx, dy = dx[keep], dy[keep]
    px = np.rint(xy[:, 0:1] + dx[None]).astype(int).ravel()
    py = np.rint(xy[:, 1:2] + dy[None]).astype(int).ravel()
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    image[py[inside], px[inside]] = color


def _polyline(image: np.ndarray, points: np.ndarray, width: float, color) -> None:
    """A polyline of `width` px through points (n, 2), in pixel coordinates."""
    for a, b in zip(points[:-1], points[1:], strict=True):
        steps = int(max(2, np.hypot(*(b - a)) * 2))
        s = np.linspace(0.0, 1.0, steps)[:, None]
        _disc(image, a + s * (b - a), width / 2, color)


def _fill_triangle(image: np.ndarray, corners: np.ndarray, color) -> None:
    h, w, _ = image.shape
    lo = np.clip(np.floor(corners.min(0)).astype(int), 0, [w - 1, h - 1])
    hi = np.clip(np.ceil(corners.max(0)).astype(int), 0, [w - 1, h - 1])
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    p = np.stack([xs.ravel(), ys.ravel()], -1).astype(float)

    def side(a, b):
        return (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])

    s0, s1, s2 = (side(corners[i], corners[(i + 1) % 3]) for i in range(3))
    inside = ((s0 >= 0) & (s1 >= 0) & (s2 >= 0)) | ((s0 <= 0) & (s1 <= 0) & (s2 <= 0))
    image[ys.ravel()[inside], xs.ravel()[inside]] = color


def draw(
    plant: PlantParams,
    shapes: LinkShapes,
    pose: np.ndarray,
    rho: np.ndarray,
    beta: np.ndarray,
    q: np.ndarray,
    simulated: tuple[int, ...] = (0, 1, 2),
    size: int = 480,
    exaggeration: float = DEFAULT_EXAGGERATION,
) -> np.ndarray:
    """The manipulator at pose (3,), sliders rho (3,), link angles beta (3,) and modal
    coordinates q (3, r), as a uint8 image (size, size, 3)."""
    geometry = plant.geometry
    image = np.empty((size, size, 3), np.uint8)
    image[...] = _BACKGROUND
    extent = geometry.base_side * 0.62  # half-width of the view, m
    scale = size / (2 * extent)

    def px(xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return np.stack([size / 2 + xy[:, 0] * scale, size / 2 - xy[:, 1] * scale], -1)

    origins = np.asarray(geometry.guide_origins)
    alpha = np.asarray(geometry.guide_angles)
    u = np.stack([np.cos(alpha), np.sin(alpha)], -1)
    for i in range(3):
        _polyline(image, px(np.stack([origins[i], origins[i] + geometry.stroke * u[i]])), 4, _GUIDE)
    w = shapes.deflection(np.nan_to_num(np.asarray(q, float)))  # (3, n)
    w = np.clip(w * exaggeration, -0.1, 0.1)
    sliders = origins + np.asarray(rho)[:, None] * u
    for i in range(3):
        direction = np.array([math.cos(beta[i]), math.sin(beta[i])])
        normal = np.array([-direction[1], direction[0]])
        points = sliders[i] + shapes.x[:, None] * direction + w[i][:, None] * normal
        color = _LINK if i in simulated else _RIGID
        _polyline(image, px(points), 4, color)
        if i in simulated:
            centres = np.interp(shapes.patches, shapes.x, np.arange(shapes.x.size))
            idx = np.clip(np.rint(centres).astype(int), 0, shapes.x.size - 1)
            _disc(image, px(points[idx]), 3.5, _PATCH)
    x, y, phi = (float(v) for v in pose)
    angles = phi + np.asarray([0.0, 2 * math.pi / 3, 4 * math.pi / 3])
    joints = np.stack([x, y]) + geometry.platform_radius * np.stack(
        [np.cos(angles), np.sin(angles)], -1
    )
    _fill_triangle(image, px(joints), _PLATFORM)
    for i in range(3):
        _disc(image, px(sliders[i]), 7, _SLIDER)
        _disc(image, px(joints[i]), 3, (20, 20, 20))
    return image
