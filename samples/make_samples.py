"""Generate the synthetic sample image pairs with ground-truth fields.

Run from the repository root::

    python samples/make_samples.py

The pairs are written next to this script, into
``<size>/<pair>/{reference.png, matching.png, field.npy}``, together with a
``manifest.json`` listing every pair.

Field convention
----------------
A ground-truth field ``u`` has shape ``(H, W, 2)`` (float32) and holds
``(dx, dy)`` in pixels (x = column, y = row, pixel centres at integer
coordinates). It is defined in the *reference* frame such that::

    reference(x) = matching(x + u(x))

i.e. ``cv2.remap(matching, gx + u[..., 0], gy + u[..., 1], cv2.INTER_LINEAR)``
approximates ``reference`` with ``gx, gy = np.meshgrid(arange(W), arange(H))``.

Each pair is built analytically from a transform ``T`` (pixel coordinates to
pixel coordinates): ``reference(x) = f(x)`` and ``matching(y) = f(T^-1(y))``
for an analytic image ``f``, hence ``u(x) = T(x) - x``. Both images are
rendered with 4x4 supersampling per pixel and quantized to 8 bits.

Everything is deterministic: there is no randomness at all.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

SAMPLES_DIR = Path(__file__).resolve().parent

SIZES = (32, 64, 128, 256)
"""Image side lengths (square images) that are generated."""

REFERENCE_SIZE = 32
"""Size at which the pixel magnitudes below are specified."""

SUPERSAMPLING = 4
"""Samples per pixel along each axis (4x4 box-filter anti-aliasing)."""

PHANTOM_MARGIN = 1.1
"""The image spans ``[-PHANTOM_MARGIN, PHANTOM_MARGIN]`` in phantom units."""

PHANTOM_WINDOW = 0.5
"""Phantom values ``[0, PHANTOM_WINDOW]`` are mapped linearly to 0..255."""

TRANSLATION_PX = (1.5, -1.0)
"""(dx, dy) of the ``translation`` pair, in px at ``REFERENCE_SIZE``."""

TEMPLATE_SHIFT_PX = (2.0, 1.0)
"""(dx, dy) of the ``template_shift`` pair, in px at ``REFERENCE_SIZE``."""

ELASTIC_MAX_PX = 2.0
"""Maximum displacement magnitude of ``elastic``, in px at ``REFERENCE_SIZE``."""

ELASTIC_SIGMA = 0.25
"""Standard deviation of the elastic Gaussian bumps, as a fraction of size."""

ELASTIC_BUMPS = np.array(
    [
        # centre x, centre y (fractions of the side), vector dx, dy (relative)
        [0.35, 0.40, 1.0, 0.6],
        [0.65, 0.35, -0.7, 0.9],
        [0.45, 0.70, 0.8, -0.5],
        [0.70, 0.65, -0.6, -0.8],
    ]
)
"""Fixed Gaussian bumps of the elastic deformation."""

ELASTIC_ITERATIONS = 30
"""Fixed-point iterations used to invert the elastic transform."""

PLATEAU_VALUE = 0.0
"""Constant (black) value of the plateau around the template."""

PHOTO_NAME = "grace_hopper.jpg"
"""Photograph that matplotlib ships as sample data (``matplotlib.cbook.get_sample_data``)."""

PHOTO_CROP = (150, 100, 240)
"""Face crop of the photograph: left column, top row and side, in the photo's pixels."""

# Modified ("Toft") Shepp-Logan phantom, coordinates with y pointing *up*:
# intensity, semi-axis a, semi-axis b, centre x0, centre y0, angle (degrees).
SHEPP_LOGAN_ELLIPSES = np.array(
    [
        [1.0, 0.6900, 0.9200, 0.00, 0.0000, 0.0],
        [-0.8, 0.6624, 0.8740, 0.00, -0.0184, 0.0],
        [-0.2, 0.1100, 0.3100, 0.22, 0.0000, -18.0],
        [-0.2, 0.1600, 0.4100, -0.22, 0.0000, 18.0],
        [0.1, 0.2100, 0.2500, 0.00, 0.3500, 0.0],
        [0.1, 0.0460, 0.0460, 0.00, 0.1000, 0.0],
        [0.1, 0.0460, 0.0460, 0.00, -0.1000, 0.0],
        [0.1, 0.0460, 0.0230, -0.08, -0.6050, 0.0],
        [0.1, 0.0230, 0.0230, 0.00, -0.6060, 0.0],
        [0.1, 0.0230, 0.0460, 0.06, -0.6050, 0.0],
    ]
)

# Template blob, coordinates relative to the image centre in units of the
# image side, y pointing *down*: value added (0..255 scale), a, b, x0, y0,
# angle (degrees). Overall diameter is about 40 % of the side.
TEMPLATE_ELLIPSES = np.array(
    [
        [110.0, 0.200, 0.170, 0.00, 0.00, 20.0],  # body
        [80.0, 0.120, 0.100, 0.03, -0.02, 0.0],  # ring (outer) ...
        [-80.0, 0.080, 0.065, 0.03, -0.02, 0.0],  # ... minus its inside
        [-70.0, 0.050, 0.025, -0.09, 0.06, -30.0],  # dark slit
        [120.0, 0.030, 0.030, 0.08, 0.08, 0.0],  # bright dot
        [60.0, 0.040, 0.020, -0.05, -0.11, 45.0],  # small bright ellipse
    ]
)

DESCRIPTIONS = {
    "phantom_rot05": "Shepp-Logan phantom; matching rotated 5 deg clockwise "
    "(as displayed) about the image centre.",
    "phantom_rot10": "Shepp-Logan phantom; matching rotated 10 deg clockwise "
    "(as displayed) about the image centre.",
    "phantom_rot15": "Shepp-Logan phantom; matching rotated 15 deg clockwise "
    "(as displayed) about the image centre.",
    "translation": "Shepp-Logan phantom; matching translated by "
    "(1.5, -1.0) px at 32 px, scaled with size/32.",
    "elastic": "Shepp-Logan phantom; smooth invertible elastic deformation "
    "(4 tapered Gaussian bumps, max 2 px at 32 px, scaled with size/32).",
    "template_shift": "Structured template blob on a flat black plateau; "
    "matching shifted by (2, 1) px at 32 px, scaled with size/32.",
    "photo_translation": "Textured photograph (face crop of matplotlib's grace_hopper.jpg); "
    "matching translated by (1.5, -1.0) px at 32 px, scaled with size/32.",
}

PAIRS = tuple(DESCRIPTIONS)
"""Names of all generated pairs (of ``manifest.json``)."""

#: Pairs with a large rotation and scale for pre-alignment: name -> (degrees clockwise, scale).
#: They lie beyond the elastic stage's reach by design, so they live apart, in
#: ``prealign/<size>/<pair>/`` with their own ``prealign/manifest.json``: what runs the
#: registration over every pair of ``manifest.json`` (tests, benchmarks) does not take them.
SIMILARITY_PAIRS = {
    "phantom_rot30_scale095": (30.0, 0.95),
    "phantom_rot45_scale110": (45.0, 1.10),
    "photo_rot25_scale090": (25.0, 0.90),
    "photo_rot40_scale105": (40.0, 1.05),
}

PREALIGN_SIZES = (32, 64, 128)
"""Sizes of the pre-alignment pairs."""

SIMILARITY_ELASTIC_PX = 0.5
"""Maximum of the elastic part of the similarity pairs, in px at ``REFERENCE_SIZE``."""

PREALIGN_DESCRIPTIONS = {
    name: f"{'Shepp-Logan phantom' if name.startswith('phantom') else 'Textured photograph'}; "
    f"matching rotated {angle:g} deg clockwise (as displayed) and scaled by {scale:g} about "
    "the image centre, after a small elastic part (the elastic bumps, max 0.5 px at 32 px, "
    "scaled with size/32)."
    for name, (angle, scale) in SIMILARITY_PAIRS.items()
}


Transform = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
Image = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


# ---------------------------------------------------------------------------
# Sampling helpers
# ---------------------------------------------------------------------------


def pixel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the pixel-centre coordinates of a square image.

    Parameters
    ----------
    size : int
        Image side length in pixels.

    Returns
    -------
    gx, gy : ndarray, shape (size, size), float64
        Column and row coordinates of every pixel centre.
    """
    r = np.arange(size, dtype=np.float64)
    return np.meshgrid(r, r)


def supersample_grid(size: int, factor: int = SUPERSAMPLING) -> tuple[np.ndarray, np.ndarray]:
    """Return regularly spaced sub-pixel sample positions.

    Parameters
    ----------
    size : int
        Image side length in pixels.
    factor : int, optional
        Number of samples per pixel along each axis.

    Returns
    -------
    sx, sy : ndarray, shape (size, size, factor**2), float64
        Column and row coordinates of the samples of every pixel, spread
        uniformly over the pixel square ``[c - 0.5, c + 0.5]``.
    """
    offsets = (np.arange(factor) + 0.5) / factor - 0.5
    ox, oy = np.meshgrid(offsets, offsets)
    gx, gy = pixel_grid(size)
    sx = gx[..., None] + ox.ravel()[None, None, :]
    sy = gy[..., None] + oy.ravel()[None, None, :]
    return sx, sy


def render(image: Image, size: int, inverse: Transform | None = None) -> np.ndarray:
    """Render an analytic image with box-filter supersampling.

    Parameters
    ----------
    image : callable
        ``image(x, y, size) -> intensity`` evaluated at pixel coordinates.
    size : int
        Image side length in pixels.
    inverse : callable, optional
        ``T^-1``; when given the rendered image is ``image(T^-1(y))``.

    Returns
    -------
    ndarray, shape (size, size), float64
        Mean of the supersamples of every pixel (0..255 scale).
    """
    sx, sy = supersample_grid(size)
    if inverse is not None:
        sx, sy = inverse(sx, sy)
    return image(sx, sy, size).mean(axis=-1)


def quantize(image: np.ndarray) -> np.ndarray:
    """Round a 0..255 float image to uint8 (values clipped)."""
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def ellipse_mask(x: np.ndarray, y: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Indicator of a filled, rotated ellipse.

    Parameters
    ----------
    x, y : ndarray
        Coordinates (any common shape) in the ellipse's coordinate system.
    params : ndarray, shape (5,)
        ``a, b, x0, y0, angle_deg``: semi-axes, centre and rotation of the
        ``a`` axis from the x axis (counter-clockwise for y up).

    Returns
    -------
    ndarray of bool
        True inside the ellipse (boundary included).
    """
    a, b, x0, y0, angle = params
    phi = np.deg2rad(angle)
    dx, dy = x - x0, y - y0
    xr = dx * np.cos(phi) + dy * np.sin(phi)
    yr = -dx * np.sin(phi) + dy * np.cos(phi)
    return (xr / a) ** 2 + (yr / b) ** 2 <= 1.0


def sum_of_ellipses(x: np.ndarray, y: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Sum of constant-intensity ellipses.

    Parameters
    ----------
    x, y : ndarray
        Coordinates in the table's coordinate system.
    table : ndarray, shape (n, 6)
        Rows ``value, a, b, x0, y0, angle_deg``.

    Returns
    -------
    ndarray, float64
        Sum of ``value`` over the ellipses containing each point.
    """
    out = np.zeros(np.broadcast(x, y).shape)
    for row in table:  # loop over ellipses only; pixels are vectorized
        out += row[0] * ellipse_mask(x, y, row[1:])
    return out


# ---------------------------------------------------------------------------
# Analytic images
# ---------------------------------------------------------------------------


def phantom(x: np.ndarray, y: np.ndarray, size: int) -> np.ndarray:
    """Modified Shepp-Logan phantom at continuous pixel coordinates.

    Parameters
    ----------
    x, y : ndarray
        Column and row coordinates (pixel centres at integers).
    size : int
        Image side; the image centre ``(size - 1) / 2`` maps to the phantom
        origin and the image spans ``[-PHANTOM_MARGIN, PHANTOM_MARGIN]``.

    Returns
    -------
    ndarray, float64
        Displayed intensity in 0..255 (phantom values ``[0, PHANTOM_WINDOW]``
        mapped linearly, so brain ~102, inner structures ~153, skull 255).
    """
    centre = (size - 1) / 2.0
    scale = (size / 2.0) / PHANTOM_MARGIN
    px = (x - centre) / scale
    py = -(y - centre) / scale  # phantom y points up
    value = sum_of_ellipses(px, py, SHEPP_LOGAN_ELLIPSES)
    return 255.0 * np.clip(value / PHANTOM_WINDOW, 0.0, 1.0)


def template(x: np.ndarray, y: np.ndarray, size: int) -> np.ndarray:
    """Structured blob on a constant dark plateau.

    Parameters
    ----------
    x, y : ndarray
        Column and row coordinates (pixel centres at integers).
    size : int
        Image side; the blob is centred and ~40 % of the side wide.

    Returns
    -------
    ndarray, float64
        Intensity in 0..255, ``PLATEAU_VALUE`` outside the blob.
    """
    centre = (size - 1) / 2.0
    tx, ty = (x - centre) / size, (y - centre) / size
    value = PLATEAU_VALUE + sum_of_ellipses(tx, ty, TEMPLATE_ELLIPSES)
    return np.clip(value, 0.0, 255.0)


def photo_gray() -> np.ndarray:
    """The sample photograph in gray, float32 on the 0..255 scale.

    Read from matplotlib's bundled sample data (no download), decoded by
    OpenCV and converted to gray with OpenCV's BT.601 weights.
    """
    from matplotlib import cbook  # only this pair needs matplotlib

    path = cbook.get_sample_data(PHOTO_NAME, asfileobj=False)
    colour = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if colour is None:
        raise OSError(f"could not read matplotlib's sample photograph {path}")
    return cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(np.float32)


def photo(x: np.ndarray, y: np.ndarray, size: int) -> np.ndarray:
    """Face crop of the sample photograph at continuous pixel coordinates.

    Parameters
    ----------
    x, y : ndarray
        Column and row coordinates (pixel centres at integers); the image of
        side ``size`` covers the square ``PHOTO_CROP``. Coordinates outside it
        read the photograph around the crop, so shifted content is real.
    size : int
        Image side.

    Returns
    -------
    ndarray, float64
        Intensity in 0..255, bilinear in the photograph after a Gaussian
        prefilter of one supersample spacing (against aliasing at small sizes).
    """
    return sample_photo(photo_gray(), x, y, size)


def sample_photo(source: np.ndarray, x: np.ndarray, y: np.ndarray, size: int,
                 crop: tuple[int, int, int] = PHOTO_CROP) -> np.ndarray:
    """:func:`photo` of any one-channel version ``source`` of the photograph (float32).

    ``crop`` (left, top, side in the source's pixels) is the square the image covers;
    other real images pass their own.
    """
    left, top, side = crop
    scale = side / size  # photo pixels per image pixel
    sigma = scale / SUPERSAMPLING
    if sigma > 0.5:
        source = cv2.GaussianBlur(source, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    shape = np.broadcast(x, y).shape
    map_x = (left + (np.asarray(x) + 0.5) * scale - 0.5).astype(np.float32)
    map_y = (top + (np.asarray(y) + 0.5) * scale - 0.5).astype(np.float32)
    # remap takes 2-D maps: flatten whatever trailing sample axis there is
    flat_x = np.broadcast_to(map_x, shape).reshape(shape[0], -1)
    flat_y = np.broadcast_to(map_y, shape).reshape(shape[0], -1)
    values = cv2.remap(source, flat_x, flat_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REFLECT)
    return values.reshape(shape).astype(np.float64)


# ---------------------------------------------------------------------------
# Transforms (pixel coordinates -> pixel coordinates)
# ---------------------------------------------------------------------------


def scale_px(value: float, size: int) -> float:
    """Scale a magnitude given in px at ``REFERENCE_SIZE`` to ``size``."""
    return value * size / REFERENCE_SIZE


def rotation(angle_deg: float, size: int) -> tuple[Transform, Transform]:
    """Rotation about the image centre, clockwise as displayed (y down).

    Parameters
    ----------
    angle_deg : float
        Clockwise rotation angle in degrees.
    size : int
        Image side; the centre is ``((size - 1) / 2, (size - 1) / 2)``.

    Returns
    -------
    forward, inverse : callable
        ``T`` and ``T^-1``, each ``(x, y) -> (x', y')``.
    """
    c = (size - 1) / 2.0

    def rotate(theta: float) -> Transform:
        cos, sin = np.cos(theta), np.sin(theta)

        def apply(x, y):
            dx, dy = x - c, y - c
            return c + cos * dx - sin * dy, c + sin * dx + cos * dy

        return apply

    theta = np.deg2rad(angle_deg)
    return rotate(theta), rotate(-theta)


def translation(shift_px: tuple[float, float], size: int) -> tuple[Transform, Transform]:
    """Translation by a vector given in px at ``REFERENCE_SIZE``.

    Returns
    -------
    forward, inverse : callable
        ``T(x) = x + t`` and ``T^-1(y) = y - t``.
    """
    tx, ty = (scale_px(v, size) for v in shift_px)
    return (lambda x, y: (x + tx, y + ty)), (lambda x, y: (x - tx, y - ty))


def border_taper(t: np.ndarray) -> np.ndarray:
    """Smooth 1-D window, ``sin(pi t)**2``: 1 at the centre, 0 at t = 0, 1."""
    return np.sin(np.pi * t) ** 2


def elastic_raw(x: np.ndarray, y: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Unnormalized elastic displacement: tapered sum of Gaussian bumps.

    Parameters
    ----------
    x, y : ndarray
        Column and row coordinates.
    size : int
        Image side.

    Returns
    -------
    dx, dy : ndarray
        Displacement components (arbitrary overall scale).
    """
    sigma = ELASTIC_SIGMA * size
    dx = np.zeros(np.broadcast(x, y).shape)
    dy = np.zeros_like(dx)
    for cx, cy, vx, vy in ELASTIC_BUMPS:  # loop over bumps only
        r2 = (x - cx * (size - 1)) ** 2 + (y - cy * (size - 1)) ** 2
        g = np.exp(-r2 / (2.0 * sigma**2))
        dx += vx * g
        dy += vy * g
    taper = border_taper(x / (size - 1)) * border_taper(y / (size - 1))
    return dx * taper, dy * taper


def elastic(size: int) -> tuple[Transform, Transform]:
    """Smooth invertible elastic transform ``T(x) = x + d(x)``.

    ``d`` is scaled so that its maximum magnitude over the pixel centres is
    ``ELASTIC_MAX_PX`` px at ``REFERENCE_SIZE`` (scaled with size). The
    inverse is computed by the fixed-point iteration ``x <- y - d(x)``,
    which converges because ``d`` is a contraction (``|grad d| < 1``).

    Returns
    -------
    forward, inverse : callable
        ``T`` and ``T^-1``, each ``(x, y) -> (x', y')``.
    """
    gx, gy = pixel_grid(size)
    rx, ry = elastic_raw(gx, gy, size)
    gain = scale_px(ELASTIC_MAX_PX, size) / np.hypot(rx, ry).max()

    def displacement(x, y):
        dx, dy = elastic_raw(x, y, size)
        return gain * dx, gain * dy

    def forward(x, y):
        dx, dy = displacement(x, y)
        return x + dx, y + dy

    def inverse(x, y):
        ix, iy = x, y
        for _ in range(ELASTIC_ITERATIONS):
            dx, dy = displacement(ix, iy)
            ix, iy = x - dx, y - dy
        return ix, iy

    return forward, inverse


def similarity_elastic(angle_deg: float, scale: float, size: int,
                       elastic_px: float = SIMILARITY_ELASTIC_PX) -> tuple[Transform, Transform]:
    """``T(x) = S(x + e(x))``: a small elastic part ``e``, then a similarity ``S``.

    ``S`` rotates by ``angle_deg`` clockwise as displayed and scales by ``scale`` about
    the image centre ``((size - 1) / 2, (size - 1) / 2)``; ``e`` is the field of
    :func:`elastic` scaled to ``elastic_px`` (at ``REFERENCE_SIZE``; by default
    ``SIMILARITY_ELASTIC_PX``).

    Returns
    -------
    forward, inverse : callable
        ``T`` and ``T^-1``; ``T^-1 = E^-1 S^-1`` with ``E^-1`` by the fixed-point iteration.
    """
    c = (size - 1) / 2.0
    cos, sin = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    gx, gy = pixel_grid(size)
    rx, ry = elastic_raw(gx, gy, size)
    gain = scale_px(elastic_px, size) / np.hypot(rx, ry).max()

    def displacement(x, y):
        dx, dy = elastic_raw(x, y, size)
        return gain * dx, gain * dy

    def forward(x, y):
        dx, dy = displacement(x, y)
        ex, ey = x + dx - c, y + dy - c
        return c + scale * (cos * ex - sin * ey), c + scale * (sin * ex + cos * ey)

    def inverse(x, y):
        sx, sy = x - c, y - c
        bx = c + (cos * sx + sin * sy) / scale  # S^-1
        by = c + (-sin * sx + cos * sy) / scale
        ix, iy = bx, by
        for _ in range(ELASTIC_ITERATIONS):
            dx, dy = displacement(ix, iy)
            ix, iy = bx - dx, by - dy
        return ix, iy

    return forward, inverse


def field_from_transform(forward: Transform, size: int) -> np.ndarray:
    """Ground-truth field ``u(x) = T(x) - x`` at the pixel centres.

    Returns
    -------
    ndarray, shape (size, size, 2), float32
        ``(dx, dy)`` in pixels, reference frame.
    """
    gx, gy = pixel_grid(size)
    tx, ty = forward(gx, gy)
    return np.stack([tx - gx, ty - gy], axis=-1).astype(np.float32)


def jacobian_determinant(field: np.ndarray) -> np.ndarray:
    """Finite-difference determinant of the Jacobian of ``x + u(x)``."""
    dux_dy, dux_dx = np.gradient(field[..., 0].astype(np.float64))
    duy_dy, duy_dx = np.gradient(field[..., 1].astype(np.float64))
    return (1.0 + dux_dx) * (1.0 + duy_dy) - dux_dy * duy_dx


# ---------------------------------------------------------------------------
# Pairs
# ---------------------------------------------------------------------------


def pair_definition(name: str, size: int) -> tuple[Image, tuple[Transform, Transform]]:
    """Return the analytic image and the transform ``(T, T^-1)`` of a pair."""
    if name in SIMILARITY_PAIRS:
        image = phantom if name.startswith("phantom") else photo
        return image, similarity_elastic(*SIMILARITY_PAIRS[name], size)
    if name.startswith("phantom_rot"):
        return phantom, rotation(float(name[len("phantom_rot") :]), size)
    if name == "translation":
        return phantom, translation(TRANSLATION_PX, size)
    if name == "elastic":
        return phantom, elastic(size)
    if name == "template_shift":
        return template, translation(TEMPLATE_SHIFT_PX, size)
    if name == "photo_translation":
        return photo, translation(TRANSLATION_PX, size)
    if name in REAL_PAIRS:
        return real_image(name.split("_", 1)[0]), real_motion(size)
    raise ValueError(f"unknown pair {name!r}; expected one of {PAIRS}")


def make_pair(name: str, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Generate one sample pair in memory.

    Parameters
    ----------
    name : str
        One of ``PAIRS``.
    size : int
        Image side length in pixels.

    Returns
    -------
    reference : ndarray, shape (size, size), uint8
    matching : ndarray, shape (size, size), uint8
    field : ndarray, shape (size, size, 2), float32
        ``(dx, dy)`` with ``reference(x) = matching(x + field(x))``.
    """
    if name in MULTIMODAL_DESCRIPTIONS or name in REAL_MULTIMODAL_DESCRIPTIONS:
        return multimodal_pair(name, size)[:3]
    image, (forward, inverse) = pair_definition(name, size)
    reference = quantize(render(image, size))
    matching = quantize(render(image, size, inverse))
    return reference, matching, field_from_transform(forward, size)


# ---------------------------------------------------------------------------
# Checks and output
# ---------------------------------------------------------------------------


def warp_matching(matching: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Resample ``matching`` at ``x + field(x)`` (bilinear), float32 result."""
    h, w = matching.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(
        matching.astype(np.float32),
        gx + field[..., 0],
        gy + field[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def interior_mad(a: np.ndarray, b: np.ndarray, border: float = 0.1) -> float:
    """Mean absolute difference over the interior (``border`` excluded)."""
    h, w = a.shape
    bh, bw = int(round(border * h)), int(round(border * w))
    diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return float(diff[bh : h - bh, bw : w - bw].mean())


def check_pair(
    reference: np.ndarray, matching: np.ndarray, field: np.ndarray, sigma: float = 0.0
) -> tuple[float, float]:
    """Check a pair against its field.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        The two images.
    field : ndarray, shape (H, W, 2)
        Ground-truth field (reference frame).
    sigma : float, optional
        If positive, both compared images are first smoothed with a Gaussian
        of this standard deviation (px). This suppresses the bilinear
        interpolation error of sub-pixel structures (the skull is thinner
        than a pixel at 32 px), which otherwise dominates tiny motions.

    Returns
    -------
    identity, remapped : float
        Interior mean absolute differences between ``reference`` and
        ``matching``, and between ``reference`` and the remapped matching.
    """
    warped = warp_matching(matching, field)
    images = [reference.astype(np.float32), matching.astype(np.float32), warped]
    if sigma > 0:
        images = [cv2.GaussianBlur(im, (0, 0), sigma) for im in images]
    ref, mat, war = images
    return interior_mad(ref, mat), interior_mad(ref, war)


def write_pair(
    folder: Path, reference: np.ndarray, matching: np.ndarray, field: np.ndarray
) -> None:
    """Write ``reference.png``, ``matching.png`` and ``field.npy``."""
    folder.mkdir(parents=True, exist_ok=True)
    for fname, img in (("reference.png", reference), ("matching.png", matching)):
        if not cv2.imwrite(str(folder / fname), img):
            raise OSError(f"could not write {folder / fname}")
    np.save(folder / "field.npy", field)


def manifest_entry(size: int, name: str, prefix: str = "") -> dict:
    """Manifest record of one pair, paths relative to the manifest's folder."""
    rel = f"{prefix}{size}/{name}"
    return {
        "size": size,
        "pair": name,
        "reference": f"{rel}/reference.png",
        "matching": f"{rel}/matching.png",
        "field": f"{rel}/field.npy",
        "description": {**DESCRIPTIONS, **PREALIGN_DESCRIPTIONS, **MULTIMODAL_DESCRIPTIONS,
                        **REAL_DESCRIPTIONS, **REAL_MULTIMODAL_DESCRIPTIONS}[name],
        "modality": "multi" if is_multimodal(name) else "mono",
        "source": "real" if name in REAL_SOURCE_PAIRS else "synthetic",
    }


def main(out_dir: Path = SAMPLES_DIR) -> None:
    """Generate, check and write every pair plus ``manifest.json``.

    For every pair the interior mean absolute difference to the reference is
    printed for the matching image as is ("identity") and remapped by the
    field, both raw and after a 1 px Gaussian smoothing. Generation stops if
    the field does not clearly align the smoothed images or if the Jacobian
    determinant of ``x + u(x)`` is not positive. The pre-alignment pairs go to
    ``prealign/`` with their own ``prealign/manifest.json``.
    """
    print("size pair            identity remapped | smoothed: identity remapped | max|u| min detJ")
    write_set(out_dir, SIZES, PAIRS)
    write_set(out_dir / "prealign", PREALIGN_SIZES, tuple(SIMILARITY_PAIRS))


def write_set(out_dir: Path, sizes: tuple[int, ...], pairs: tuple[str, ...]) -> None:
    """Generate, check and write ``pairs`` at ``sizes`` and their ``manifest.json``."""
    manifest = []
    for size in sizes:
        extra = extra_pairs(size) if pairs == PAIRS else ()
        for name in pairs + extra:
            reference, matching, field = make_pair(name, size)
            # a multi-modal pair is checked in the matching's modality (its companion)
            companion = multimodal_pair(name, size)[3] if is_multimodal(name) else reference
            raw = check_pair(companion, matching, field)
            smooth = check_pair(companion, matching, field, sigma=1.0)
            max_u = float(np.hypot(field[..., 0], field[..., 1]).max())
            min_jac = float(jacobian_determinant(field).min())
            print(
                f"{size:4d} {name:15s} {raw[0]:8.3f} {raw[1]:8.3f} |"
                f"           {smooth[0]:8.3f} {smooth[1]:8.3f} | {max_u:6.3f} {min_jac:7.3f}"
            )
            if min_jac <= 0 or not smooth[1] <= 0.5 * smooth[0]:
                raise RuntimeError(f"convention check failed for {size}/{name}")
            write_pair(out_dir / str(size) / name, reference, matching, field)
            manifest.append(manifest_entry(size, name))
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")


# ---------------------------------------------------------------------------
# Multi-modal pairs: the same scene and motion, the matching image in another contrast

#: Intensity remaps of the matching image, by name: ``remap(v)`` for v on the 0..1 scale.
#: ``t2bias`` adds a smooth multiplicative bias field on top (:func:`bias_field`).
T2_LIKE_LEVELS = (
    # phantom levels (background, brain, inner structures, skull) -> T2-like levels:
    # dark background, brain and skull swapped in brightness, inner structures darker
    (0.0, 0.4, 0.6, 0.8, 1.0),
    (0.05, 0.75, 0.35, 0.9, 0.15),
)

MULTIMODAL_REMAPS = {
    "inverted": lambda v: 1.0 - v,
    # non-monotone (up, then down): 0 -> 0.5, brain 0.4 -> 0.98, 0.6 -> 0.79, skull 1 -> 0
    "nonmonotone": lambda v: 0.5 + 0.5 * np.sin(1.5 * np.pi * v),
    "t2bias": lambda v: np.interp(v, *T2_LIKE_LEVELS),
}

BIAS_AMPLITUDE = 0.3
"""Relative amplitude of the ``t2bias`` bias field (multiplier in ``[1 - a, 1 + a]``)."""

PHOTO_CHANNELS = (2, 0)
"""Colour channels (OpenCV BGR order) of ``photo_channels``: red reference, blue matching."""

MULTIMODAL_BASES = ("phantom_rot10", "elastic")
"""Mono-modal pairs whose matching image is remapped (the issue's rotation and elastic field)."""

MULTIMODAL_DESCRIPTIONS = {
    **{
        f"{base}_{remap}": f"{base} with the matching image's intensities {text}."
        for base in MULTIMODAL_BASES
        for remap, text in (
            ("inverted", "inverted (255 - I)"),
            ("nonmonotone", "remapped non-monotonically, 0.5 + 0.5 sin(1.5 pi I) on 0..1"),
            ("t2bias", "remapped to a T2-like contrast (piecewise linear, brain and skull "
                       "swapped in brightness) times a smooth bias field (+-30 %)"),
        )
    },
    "photo_channels": "Two colour channels of one photograph (face crop of matplotlib's "
    "grace_hopper.jpg): red reference, blue matching with the elastic deformation.",
}

MULTIMODAL_PAIRS = tuple(MULTIMODAL_DESCRIPTIONS)
"""Names of the multi-modal pairs (manifest ``"modality": "multi"``)."""

MULTIMODAL_SIZES = (32, 64, 128, 256)
"""Sizes of the multi-modal pairs."""


def bias_field(size: int) -> np.ndarray:
    """Smooth multiplicative bias ``1 + a cos(...)`` over the image (size-independent shape)."""
    gx, gy = pixel_grid(size)
    u, v = gx / (size - 1), gy / (size - 1)
    return 1.0 + BIAS_AMPLITUDE * np.cos(np.pi * (0.8 * u + 0.5 * v - 0.3))


def remapped_image(image: Image, remap: str) -> Image:
    """The analytic ``image`` in another contrast, ``MULTIMODAL_REMAPS[remap]`` on 0..1.

    The remap is applied before the supersampling average, as an acquisition in
    that contrast would show the scene (not to the 8-bit pixels afterwards).
    """
    return lambda x, y, size: 255.0 * MULTIMODAL_REMAPS[remap](image(x, y, size) / 255.0)


def photo_channel(channel: int) -> Image:
    """The analytic image of one colour channel (BGR index) of the sample photograph."""
    from matplotlib import cbook  # only the photograph pairs need matplotlib

    path = cbook.get_sample_data(PHOTO_NAME, asfileobj=False)
    colour = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if colour is None:
        raise OSError(f"could not read matplotlib's sample photograph {path}")
    source = np.ascontiguousarray(colour[..., channel], dtype=np.float32)
    return lambda x, y, size: sample_photo(source, x, y, size)


def multimodal_pair(name: str, size: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One multi-modal pair and its companion, the reference in the matching's modality.

    Returns
    -------
    reference, matching : ndarray, shape (size, size), uint8
    field : ndarray, shape (size, size, 2), float32
        ``(dx, dy)``: ``companion(x) = matching(x + field(x))``.
    companion : ndarray, shape (size, size), uint8
        What the reference looks like in the matching image's contrast (for the checks).
    """
    if name in REAL_MULTIMODAL_DESCRIPTIONS:
        forward, inverse = real_motion(size)
        ref_image, mat_image = (real_image(source) for source in HISTOLOGY_STAINS)
        companion = quantize(render(mat_image, size))
        return (quantize(render(ref_image, size)), quantize(render(mat_image, size, inverse)),
                field_from_transform(forward, size), companion)
    if name == "photo_channels":
        forward, inverse = elastic(size)
        ref_image, mat_image = (photo_channel(c) for c in PHOTO_CHANNELS)
        companion = quantize(render(mat_image, size))
        return (quantize(render(ref_image, size)), quantize(render(mat_image, size, inverse)),
                field_from_transform(forward, size), companion)
    base, remap = name.rsplit("_", 1)
    if base not in MULTIMODAL_BASES or remap not in MULTIMODAL_REMAPS:
        raise ValueError(f"unknown multi-modal pair {name!r}; expected one of {MULTIMODAL_PAIRS}")
    image, (forward, inverse) = pair_definition(base, size)
    other = remapped_image(image, remap)
    bias = bias_field(size) if remap == "t2bias" else 1.0  # in the matching's frame
    return (quantize(render(image, size)), quantize(bias * render(other, size, inverse)),
            field_from_transform(forward, size), quantize(bias * render(other, size)))


# ---------------------------------------------------------------------------
# Pairs from real images that installed packages ship: a medical slice and a histology image

#: Where each real image comes from: (package, file in its bundled data).
REAL_FILES = {"mri": ("matplotlib", "s1045.ima.gz"), "histology": ("scikit-image", "ihc.png")}

#: Crop of each real source (left column, top row, side, in the source's pixels): all of it.
REAL_CROPS = {"mri": (0, 0, 256), "histology": (0, 0, 512)}

REAL_ROTATION_DEG = 3.0
"""Rotation (clockwise as displayed) of the real-image pairs, after the elastic bumps."""

REAL_SIZES = (64, 128, 256)
"""Sizes of the real-image pairs (at 32 px little of either image's structure is left)."""

HISTOLOGY_STAINS = ("hematoxylin", "dab")
"""Stains of ``histology_stains`` after colour deconvolution: reference, matching."""

_MOTION = (f"matching deformed by the elastic bumps (max 2 px at 32 px, scaled with size/32), "
           f"then rotated {REAL_ROTATION_DEG:g} deg clockwise about the image centre")
REAL_DESCRIPTIONS = {
    "mri_elastic": "MRI slice (matplotlib's sample s1045.ima.gz, 256 x 256 16-bit, whole "
    f"slice); {_MOTION}.",
    "histology_elastic": "Histology image (scikit-image's immunohistochemistry sample ihc.png, "
    f"512 x 512 RGB, whole image, in gray); {_MOTION}.",
}
REAL_MULTIMODAL_DESCRIPTIONS = {
    "histology_stains": "Two stains of one histology image (scikit-image's ihc.png, colour "
    "deconvolution by skimage.color.rgb2hed): hematoxylin reference, DAB matching; "
    f"{_MOTION}.",
}
REAL_PAIRS = tuple(REAL_DESCRIPTIONS)
"""Mono-modal pairs made from real images, at ``REAL_SIZES``."""

REAL_SOURCE_PAIRS = {"photo_translation", "photo_channels", *REAL_DESCRIPTIONS,
                     *REAL_MULTIMODAL_DESCRIPTIONS}
"""Pairs made from real images (manifest ``"source": "real"``); the rest are synthetic."""


def is_multimodal(name: str) -> bool:
    """Whether ``name`` is a multi-modal pair (manifest ``"modality": "multi"``)."""
    return name in MULTIMODAL_DESCRIPTIONS or name in REAL_MULTIMODAL_DESCRIPTIONS


def extra_pairs(size: int) -> tuple[str, ...]:
    """Pairs written at ``size`` beside ``PAIRS``: real-image ones, then multi-modal ones."""
    real = size in REAL_SIZES
    return ((REAL_PAIRS if real else ()) + (MULTIMODAL_PAIRS if size in MULTIMODAL_SIZES else ())
            + (tuple(REAL_MULTIMODAL_DESCRIPTIONS) if real else ()))


def real_motion(size: int) -> tuple[Transform, Transform]:
    """The real-image pairs' transform: the elastic bumps, then a small rotation."""
    return similarity_elastic(REAL_ROTATION_DEG, 1.0, size, elastic_px=ELASTIC_MAX_PX)


def _packaged_file(package: str, name: str) -> Path:
    """Path of a data file that ``package`` ships (matplotlib's sample data, skimage's data)."""
    if package == "matplotlib":
        from matplotlib import cbook

        return Path(cbook.get_sample_data(name, asfileobj=False))
    try:
        import skimage.data
    except ImportError:
        raise SystemExit("the histology pairs need scikit-image's bundled data: "
                         "pip install 'jacreg[samples]' (a dev-only extra)") from None
    return Path(skimage.data.__file__).parent / name


def stretch(values: np.ndarray) -> np.ndarray:
    """Percentiles 0.5 .. 99.5 of ``values`` mapped linearly onto 0..255 (float32, clipped)."""
    low, high = np.percentile(values, (0.5, 99.5))
    return np.clip(255.0 * (values - low) / (high - low), 0.0, 255.0).astype(np.float32)


def real_source(kind: str) -> np.ndarray:
    """One real source image on the 0..255 scale (float32): ``mri``, ``histology`` or a stain.

    The MRI slice is 16-bit big-endian raw data (values 0..215), scaled by its maximum;
    the histology image is turned gray with OpenCV's BT.601 weights; a stain is the
    stretched channel of ``skimage.color.rgb2hed``.
    """
    if kind == "mri":
        import gzip

        raw = gzip.decompress(_packaged_file(*REAL_FILES["mri"]).read_bytes())
        slice_ = np.frombuffer(raw, dtype=">u2").reshape(256, 256).astype(np.float32)
        return 255.0 * slice_ / slice_.max()
    colour = cv2.imread(str(_packaged_file(*REAL_FILES["histology"])), cv2.IMREAD_COLOR)
    if colour is None:
        raise OSError("could not read scikit-image's histology sample ihc.png")
    if kind == "histology":
        return cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(np.float32)
    from skimage.color import rgb2hed  # dev-only: make samples, never the package or tests

    stains = rgb2hed(cv2.cvtColor(colour, cv2.COLOR_BGR2RGB))
    return stretch(stains[..., {"hematoxylin": 0, "eosin": 1, "dab": 2}[kind]])


def real_image(kind: str) -> Image:
    """The analytic image of a real source (``REAL_CROPS`` of its family, whole image)."""
    source = real_source(kind)
    crop = REAL_CROPS["mri" if kind == "mri" else "histology"]
    return lambda x, y, size: sample_photo(source, x, y, size, crop=crop)


if __name__ == "__main__":
    main()
