"""Pre-alignment: a global transform estimated before the elastic stage (numerics only).

Arrays in, a ``(2, 3)`` float64 matrix ``A`` out, acting on homogeneous reference pixel
coordinates ``(x, y, 1)`` (x = column, y = row, pixel centres at integers) and giving
the matching pixel: ``M(A x) ~ R(x)``. That is the convention of the run's field,
``R(x) = M(x + u(x))``, for the affine map ``u(x) = A x - x``.

Kinds
-----
``none``
    The identity.
``translation``
    ``A = [I | t]``.
``rigid``
    Rotation and translation (a Euclidean motion, ``cv2.MOTION_EUCLIDEAN``): no scale.
``similarity``
    Rotation, one scale and translation (``rigid`` cannot follow a zoom).
``affine``
    All six parameters.

Estimators (``method``)
-----------------------
``ecc``
    OpenCV's ECC (``cv2.findTransformECC``) coarse to fine from the identity; it
    maximises the correlation coefficient locally, so it finds large rotations only
    from a good start.
``phase``
    Phase correlation (``cv2.phaseCorrelate``) for the translation and, for rotation
    and scale, on the log-polar resampled magnitude spectra (Reddy and Chatterji 1996):
    global, no start needed, but easily misled when the image's own spectrum is nearly
    rotation-symmetric or dominated by its border (the phantom pairs: off by 10-40 px).
``phase+ecc``
    ECC from the identity and from the phase estimate, coarse to fine; the start whose
    ECC result correlates best at the coarsest level is refined.
``multistart`` (default)
    ``phase+ecc`` plus ECC from rotations by every ``START_STEP`` (30) degrees at the
    coarsest level (32 px, a few ms each). On the bundled pairs with 25-45 degrees and
    scale 0.9-1.1 it is the only estimator that recovers every pair (end-point error
    within 0.15 px of the exact similarity's); ECC alone misses the photo pairs at 40
    degrees, phase correlation the phantom pairs (the README's pre-alignment section
    has the table and the command that measures it).

The guard (:func:`guarded_estimate`)
------------------------------------
An estimate is kept only when it makes the pair measurably more alike than the identity
and than the next simpler model's estimate (NGF dissimilarity lower by a margin, mutual
information not lower, both on the coarsest level); otherwise the next simpler model is
tried (affine -> similarity -> rigid -> translation), and the identity is the last resort.
``auto`` tries similarity, rigid and translation. Unguarded, a similarity fit explains part
of a purely elastic field by a zoom of 2-3 % and a turn of 6 degrees, which leaves the
elastic stage worse off than not moving (the README's pre-alignment section has the
measurement).

All work on ``on="gradient"`` (default; the gradient magnitude of the smoothed images,
which an intensity inversion or another modality's contrast leaves comparable: on an
inverted matching image the intensity variant fails, the gradient one does not) or
``on="intensity"``.

References
----------
Evangelidis and Psarakis, "Parametric image alignment using enhanced correlation
coefficient maximization", IEEE PAMI 30(10), 2008. Reddy and Chatterji, "An FFT-based
technique for translation, rotation, and scale-invariant image registration", IEEE TIP
5(8), 1996.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from .metrics import mutual_information

KINDS = ("none", "translation", "rigid", "similarity", "affine")
#: What :func:`guarded_estimate` accepts: a kind, or ``auto`` (the best guarded of
#: similarity, rigid and translation, without a warning when it settles lower).
CHOICES = KINDS + ("auto",)
#: The models a request falls back through, most general first (``none`` is the last resort).
FALLBACKS = {
    "affine": ("affine", "similarity", "rigid", "translation"),
    "similarity": ("similarity", "rigid", "translation"),
    "auto": ("similarity", "rigid", "translation"),
    "rigid": ("rigid", "translation"),
    "translation": ("translation",),
    "none": (),
}
METHODS = ("multistart", "phase+ecc", "ecc", "phase")
FEATURES = ("gradient", "intensity")
_ECC_MOTION = {
    "translation": cv2.MOTION_TRANSLATION,
    "rigid": cv2.MOTION_EUCLIDEAN,
    "similarity": cv2.MOTION_AFFINE,  # projected back onto similarities after each level
    "affine": cv2.MOTION_AFFINE,
}
#: Coarsest pyramid level side (px): the estimate starts where the images are this small.
COARSEST_SIDE = 32
#: Longest side (px) of the pyramid level that phase correlation runs on.
PHASE_SIDE = 256
#: Longest side (px) of the finest pyramid level ECC refines on (:func:`estimate`); larger
#: images have their translation scaled up from there. The 512 px level cost more than all
#: the coarser ones together (its three models' ECC 129 of 206 ms on the 512 px scaling
#: pair) for sub-pixel changes that the elastic stage makes anyway: with 256 instead of
#: 512 the pre-alignment of the 512 / 1024 / 2048 px scaling pairs took 0.11 / 0.12 / 0.20 s
#: instead of 0.19-0.26 / 0.27 / 0.50 s, and their registrations' EPE ratio went
#: 0.0049 -> 0.0050, 0.0046 -> 0.0047 and stayed 0.0056. Images up to 256 px are unchanged;
#: one of 257-511 px now ends on its half-size level (a 300 px image on 150 px): on the 300
#: and 384 px scaling pairs 0.17 / 0.27 s -> 0.08 / 0.15 s, EPE ratio 0.0083 both, 0.0126 -> 0.0121.
ECC_FINEST_SIDE = 256
#: Rotation step (degrees) of the starts of ``method="multistart"``.
START_STEP = 30
#: Angle samples of the log-polar spectra (over 360 degrees).
POLAR_ANGLES = 360
#: Gradient regularisation of the guard's NGF, relative to the mean gradient norm.
GUARD_EPS = 0.2
#: A model is kept when it lowers the guard's NGF dissimilarity of the identity by this
#: fraction (see :func:`guarded_estimate`; on the bundled pairs the spurious fits of the
#: elastic pairs lower it by at most 3.5 %, a true 5-degree rotation by 5-6 %) ...
GUARD_MARGIN = 0.045
#: ... and that of the next simpler model's estimate by this one (a rotation over a shift:
#: 4-5 % at 5 degrees; a similarity over a rigid fit: at least 8 % for a true scale of
#: 5-10 %, at most 2.4 % for the spurious ones).
GUARD_STEP_MARGIN = 0.02
#: Histogram bins per image of the guard's mutual information (at <= 63 px: 16 keeps the
#: joint histogram populated).
GUARD_BINS = 16

#: Share of the reference frame a kept transform must still cover with matching pixels. The
#: guard compares similarities over the pixels both cover; over a small overlap, left by a
#: fit that slides the image half away, a chance match of a few edges passes (the two-stain
#: histology pair: 29 degrees and 82 px at 128 px, 0.46 covered, EPE ratio 17.6). The true
#: transforms of the bundled pairs (up to 45 degrees with a scale of 1.1) cover 0.63 or more.
GUARD_MIN_COVERAGE = 0.55

#: A fit that lowers the NGF dissimilarity by only this share of the margin still passes when
#: it raises the mutual information by :data:`GUARD_MI_RISE` (relative). Across a non-monotone
#: or T2-like contrast the edge measure gains less for a correct fit (the phantom turned 10
#: degrees: 2.9-4.3 % where the margin is 4.5 %), while the mutual information rises by
#: 9.5-20 %; the spurious fits of the bundled elastic and two-channel pairs raise it by 6.3 %
#: at most.
GUARD_MI_ASSIST = 0.55
GUARD_MI_RISE = 0.09


@dataclass(frozen=True)
class Guarded:
    """What :func:`guarded_estimate` kept.

    Attributes
    ----------
    matrix : ndarray, shape (2, 3)
        The kept transform (the identity when nothing passed).
    kept : str
        Its model: one of :data:`KINDS` (``"none"`` when nothing passed).
    requested : str
        The kind asked for, one of :data:`CHOICES`.
    """

    matrix: np.ndarray
    kept: str
    requested: str

    @property
    def rejected(self) -> bool:
        """True when an explicit request (not ``auto`` or ``none``) was not kept."""
        return self.requested not in ("auto", "none") and self.kept != self.requested


def guarded_estimate(reference: np.ndarray, matching: np.ndarray, kind: str = "auto", *,
                     margin: float = GUARD_MARGIN, step_margin: float = GUARD_STEP_MARGIN,
                     **options) -> Guarded:
    """:func:`estimate`, kept only where it makes the pair measurably more alike.

    The models of ``FALLBACKS[kind]`` are estimated and tried most general first; the
    first one kept is the first that *passes* both against the identity and against
    the estimate of the next simpler model. ``B`` passes against ``A`` when, on the
    coarsest pyramid level (the one the estimate's start is chosen on) and the pixels
    both cover, it lowers the NGF dissimilarity (:func:`gradient_dissimilarities`) by
    at least ``margin`` (against the identity) or ``step_margin`` (against the simpler
    model), relative, and does not lower the mutual information of the intensities;
    a smaller NGF gain (:data:`GUARD_MI_ASSIST` of the margin) passes when the mutual
    information rises by :data:`GUARD_MI_RISE`. A fit must also leave
    :data:`GUARD_MIN_COVERAGE` of the reference covered. Both measures are
    modality-independent; NGF judges the edges, and mutual information vetoes a fit
    that NGF alone likes on a non-monotone contrast, or vouches for one whose edges
    change contrast too much for NGF to gain the full margin. When no model passes,
    the identity is kept.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
    kind : {'none', 'translation', 'rigid', 'similarity', 'affine', 'auto'}
    margin, step_margin : float
        Relative decrease of the NGF dissimilarity a model must bring over the identity
        and over the next simpler model.
    **options
        Passed to :func:`estimate` (``method``, ``on``, ...).

    Returns
    -------
    Guarded
    """
    if kind not in CHOICES:
        raise ValueError(f"kind={kind!r} is not one of {', '.join(CHOICES)}")
    chain = FALLBACKS[kind]
    levels = pyramid(_features(reference, "intensity"), _features(matching, "intensity"))
    matrices: dict[str, np.ndarray] = {}

    def fitted(model: str) -> np.ndarray:  # each model estimated once, and only when needed
        if model not in matrices:
            matrices[model] = estimate(reference, matching, model, **options)
        return matrices[model]

    for index, model in enumerate(chain):
        against = [(identity, margin)]
        if index + 1 < len(chain):
            against.append((functools.partial(fitted, chain[index + 1]), step_margin))
        # the identity first: a model that does not beat it needs no simpler estimate
        if all(_passes(levels, base(), fitted(model), needed) for base, needed in against):
            return Guarded(fitted(model), model, kind)
    return Guarded(identity(), "none", kind)


def _passes(levels: list[tuple[np.ndarray, np.ndarray]], base: np.ndarray,
            candidate: np.ndarray, margin: float) -> bool:
    """Whether ``candidate`` beats ``base`` on the coarsest level (see :func:`guarded_estimate`)."""
    level = len(levels) - 1
    ref, mat = levels[level]
    scaled = [_to_level(base, level), _to_level(candidate, level)]
    covered = _covered(scaled[1], ref.shape)
    if covered.mean() < GUARD_MIN_COVERAGE:
        return False
    common = _covered(scaled[0], ref.shape) & covered
    if common.sum() < 16:
        return False
    base_d, candidate_d = _dissimilarities(ref, mat, scaled, common)
    base_mi, candidate_mi = (
        mutual_information(ref[common], np.clip(resample(mat, m), 0, 1)[common], GUARD_BINS)
        for m in scaled)
    if candidate_mi < base_mi:
        return False
    drop = 1 - candidate_d / base_d if base_d > 0 else 0.0
    return drop >= margin or (drop >= GUARD_MI_ASSIST * margin
                              and candidate_mi >= (1 + GUARD_MI_RISE) * base_mi)


def identity() -> np.ndarray:
    """The ``(2, 3)`` identity matrix."""
    return np.eye(2, 3)


def estimate(reference: np.ndarray, matching: np.ndarray, kind: str = "similarity", *,
             method: str = "multistart", on: str = "gradient", iterations: int = 100,
             finest_side: int = ECC_FINEST_SIDE) -> np.ndarray:
    """Estimate the global transform from reference pixels to matching pixels.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        Gray images of one size, any real dtype (scaled to [0, 1] by their range).
    kind : {'none', 'translation', 'rigid', 'similarity', 'affine'}
        The transform's family.
    method : {'multistart', 'phase+ecc', 'ecc', 'phase'}
        Estimator, see the module docstring.
    on : {'gradient', 'intensity'}
        What the estimators compare.
    iterations : int
        ECC iterations per pyramid level (it also stops when the parameters change by
        less than 1e-6).
    finest_side : int
        ECC refines down to the pyramid level whose longer side is at most this (the
        translation is scaled up from there); large images cost no more than this.

    Returns
    -------
    ndarray, shape (2, 3), float64
        ``A`` with ``matching(A (x, y, 1)) ~ reference(x, y)``.
    """
    _check(reference, matching, kind, method, on)
    if kind == "none":
        return identity()
    matrix = _estimate(reference, matching, kind, method, on, iterations, finest_side)
    # OpenCV's ECC result varies in the last bits (seen: 1e-9) from one process to the
    # next; a sweep or batch must give the same run in a pool worker as in the parent,
    # so the estimate is kept on a grid far below any visible effect (and projected again,
    # so that a rigid one stays exactly rigid)
    rounded = np.column_stack([np.round(matrix[:, :2], 5), np.round(matrix[:, 2], 4)])
    return project(rounded, kind, reference.shape)


def _estimate(reference, matching, kind, method, on, iterations, finest_side) -> np.ndarray:
    """:func:`estimate` after its checks."""
    levels = pyramid(_features(reference, on), _features(matching, on))
    starts = [identity()]
    if method in ("phase", "phase+ecc", "multistart"):
        # the finest level up to PHASE_SIDE: the log-polar angle and scale gain from size
        level = next(i for i, (ref, _) in enumerate(levels)
                     if max(ref.shape) <= PHASE_SIDE or i == len(levels) - 1)
        starts.append(_from_level(phase_estimate(*levels[level], kind), level))
        if method == "phase":
            return project(starts[-1], kind, reference.shape)
    if method == "multistart" and kind != "translation":
        shape = reference.shape
        starts += [similarity_matrix(angle, 1.0, (0, 0), shape)
                   for angle in np.arange(1, 360 // START_STEP) * START_STEP]
    coarsest = len(levels) - 1
    ref, mat = levels[coarsest]
    solved = [_ecc(ref, mat, _to_level(start, coarsest), kind, iterations) for start in starts]
    matrix = _from_level(max(solved, key=lambda m: _score(ref, mat, m)), coarsest)
    for level in range(coarsest - 1, -1, -1):
        ref, mat = levels[level]
        if max(ref.shape) > finest_side:
            break  # the finer levels would cost time for sub-pixel changes
        matrix = _from_level(_ecc(ref, mat, _to_level(matrix, level), kind, iterations), level)
    return project(matrix, kind, reference.shape)


def _check(reference, matching, kind, method, on) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r} is not one of {', '.join(KINDS)}")
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not one of {', '.join(METHODS)}")
    if on not in FEATURES:
        raise ValueError(f"on={on!r} is not one of {', '.join(FEATURES)}")
    if reference.ndim != 2 or reference.shape != matching.shape:
        raise ValueError(f"need two gray images of one size, got {reference.shape} and "
                         f"{matching.shape}")


def _features(image: np.ndarray, on: str) -> np.ndarray:
    """float32 on [0, 1]: the image, or its gradient magnitude after a 1 px Gaussian."""
    data = image.astype(np.float32)
    low, high = float(data.min()), float(data.max())
    data = (data - low) / (high - low) if high > low else np.zeros_like(data)
    if on == "intensity":
        return data
    smooth = cv2.GaussianBlur(data, (0, 0), 1.0)
    magnitude = cv2.magnitude(cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3),
                              cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3))
    top = float(magnitude.max())
    return magnitude / top if top > 0 else magnitude


def pyramid(reference: np.ndarray, matching: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(R_0, M_0), (R_1, M_1), ...]``, level ``l`` halved ``l`` times (``cv2.pyrDown``).

    Halving stops before the shorter side would drop below :data:`COARSEST_SIDE`. A
    pixel ``x`` of level ``l`` is the pixel ``2^l x`` of level 0 (``pyrDown`` keeps the
    even rows and columns of the smoothed image).
    """
    levels = [(reference, matching)]
    while min(levels[-1][0].shape) // 2 >= COARSEST_SIDE:
        levels.append(tuple(cv2.pyrDown(image) for image in levels[-1]))
    return levels


def _to_level(matrix: np.ndarray, level: int) -> np.ndarray:
    """A full-size matrix expressed in the pixels of ``level``: ``S^-1 A S``, ``S = 2^l``."""
    scaled = matrix.copy()
    scaled[:, 2] /= 2.0 ** level
    return scaled


def _from_level(matrix: np.ndarray, level: int) -> np.ndarray:
    scaled = matrix.copy()
    scaled[:, 2] *= 2.0 ** level
    return scaled


def _ecc(reference: np.ndarray, matching: np.ndarray, start: np.ndarray, kind: str,
         iterations: int) -> np.ndarray:
    """One ECC solve from ``start``; the start itself if ECC does not converge."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 1e-6)
    warp = project(start, kind, reference.shape).astype(np.float32)
    try:
        _, warp = cv2.findTransformECC(reference, matching, warp, _ECC_MOTION[kind], criteria,
                                       None, 1)
    except cv2.error:  # "the algorithm stopped before its convergence": keep the start
        return start
    return project(warp.astype(np.float64), kind, reference.shape)


def project(matrix: np.ndarray, kind: str, shape: tuple[int, int]) -> np.ndarray:
    """The nearest matrix of ``kind`` (in the linear part), keeping where the centre goes.

    ``translation`` drops the linear part, ``similarity`` keeps ``[[a, -b], [b, a]]``
    with ``a``, ``b`` the means of the rotation-like entries, ``rigid`` additionally
    divides by the scale ``sqrt(a^2 + b^2)``.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if kind in ("affine", "none"):
        return matrix.copy() if kind == "affine" else identity()
    linear = matrix[:, :2]
    if kind == "translation":
        new_linear = np.eye(2)
    else:
        a = (linear[0, 0] + linear[1, 1]) / 2
        b = (linear[1, 0] - linear[0, 1]) / 2
        if kind == "rigid":
            norm = np.hypot(a, b)
            a, b = (a / norm, b / norm) if norm > 0 else (1.0, 0.0)
        new_linear = np.array([[a, -b], [b, a]])
    centre = np.array([(shape[1] - 1) / 2, (shape[0] - 1) / 2])
    target = linear @ centre + matrix[:, 2]
    return np.column_stack([new_linear, target - new_linear @ centre])


def similarity_matrix(angle_deg: float, scale: float, shift: tuple[float, float],
                      shape: tuple[int, int]) -> np.ndarray:
    """``A x = c + s R(angle) (x - c) + shift``: clockwise as displayed (y down), about the
    image centre ``c = ((W - 1) / 2, (H - 1) / 2)``."""
    theta = np.deg2rad(angle_deg)
    linear = scale * np.array([[np.cos(theta), -np.sin(theta)],
                               [np.sin(theta), np.cos(theta)]])
    centre = np.array([(shape[1] - 1) / 2, (shape[0] - 1) / 2])
    return np.column_stack([linear, centre - linear @ centre + np.asarray(shift, float)])


def gradient_dissimilarities(reference: np.ndarray, matching: np.ndarray,
                              matrices: list[np.ndarray], *, level: int | None = None
                              ) -> list[float]:
    """``1 - NGF`` of the pair resampled by each matrix, on the pixels all of them cover.

    NGF is the mean over those pixels of the squared cosine of the angle between the
    gradients of ``R`` and of ``M(A x)``, each regularised by ``GUARD_EPS`` x its mean
    gradient norm (Haber and Modersitzki 2006): parallel and antiparallel edges count
    alike, so an inverted or otherwise remapped contrast scores as the original does.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
    matrices : list of ndarray, shape (2, 3)
        Full-size matrices, as :func:`estimate` returns them.
    level : int, optional
        Pyramid level (:func:`pyramid`) to compare on; the coarsest by default, the one
        the estimate's start is chosen on.

    Returns
    -------
    list of float
        One dissimilarity in [0, 1] per matrix, lower is more alike.
    """
    levels = pyramid(_features(reference, "intensity"), _features(matching, "intensity"))
    level = len(levels) - 1 if level is None else min(level, len(levels) - 1)
    ref, mat = levels[level]
    scaled = [_to_level(np.asarray(m, dtype=np.float64), level) for m in matrices]
    common = np.logical_and.reduce([_covered(m, ref.shape) for m in scaled])
    if common.sum() < 16:
        return [1.0] * len(matrices)
    return _dissimilarities(ref, mat, scaled, common)


def _dissimilarities(ref: np.ndarray, mat: np.ndarray, matrices: list[np.ndarray],
                     common: np.ndarray) -> list[float]:
    """``1 - NGF`` of ``ref`` and ``mat`` resampled by each (level) matrix, over ``common``."""
    ref_gradient = _unit_gradient(ref, common)
    return [1.0 - float(((ref_gradient * _unit_gradient(resample(mat, m), common)).sum(axis=-1)
                         ** 2)[common].mean()) for m in matrices]


def _covered(matrix: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Reference pixels whose 3x3 neighbourhood maps inside the matching image."""
    h, w = shape
    inside = cv2.warpAffine(np.ones((h, w), np.float32), matrix, (w, h),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) >= 1.0 - 1e-6
    # Sobel on a replicated border sees a false edge-free strip: keep a pixel away from it
    return cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _unit_gradient(image: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """``g / sqrt(|g|^2 + eps^2)``, ``(H, W, 2)``, ``eps = GUARD_EPS`` x mean ``|g|`` inside."""
    smooth = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    gradient = np.stack([cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3),
                         cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)], axis=-1)
    norm = np.linalg.norm(gradient, axis=-1)
    eps = GUARD_EPS * float(norm[inside].mean()) + 1e-12  # + tiny: a flat image scores 0
    return gradient / np.sqrt(norm**2 + eps**2)[..., None]


def angle_and_scale(matrix: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees, clockwise as displayed) and scale of a matrix's similarity part."""
    a = (matrix[0, 0] + matrix[1, 1]) / 2
    b = (matrix[1, 0] - matrix[0, 1]) / 2
    return float(np.degrees(np.arctan2(b, a))), float(np.hypot(a, b))


def phase_estimate(reference: np.ndarray, matching: np.ndarray, kind: str) -> np.ndarray:
    """Phase-correlation estimate of ``kind`` (``affine`` gets the similarity).

    Rotation and scale come from the log-polar magnitude spectra, which a translation
    leaves unchanged; the spectrum's symmetry leaves the angle ambiguous by 180 degrees,
    so both are tried and the one whose translated result correlates best is kept.
    """
    shape = reference.shape
    if kind == "translation":
        return _with_translation(identity(), reference, matching)[0]
    angle, scale = _rotation_scale(reference, matching)
    if kind == "rigid":
        scale = 1.0
    candidates = [_with_translation(similarity_matrix(a, scale, (0, 0), shape), reference,
                                    matching) for a in (angle, angle + 180.0)]
    return max(candidates, key=lambda pair: pair[1])[0]


def resample(matching: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``M_pre(x) = M(A x)``: the matching image carried into the reference frame.

    Linear interpolation, border replicate (``cv2.warpAffine`` with ``WARP_INVERSE_MAP``).
    """
    h, w = matching.shape[:2]
    return cv2.warpAffine(matching, np.asarray(matrix, dtype=np.float64), (w, h),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _with_translation(linear_only: np.ndarray, reference: np.ndarray,
                      matching: np.ndarray) -> tuple[np.ndarray, float]:
    """``linear_only`` with the translation found by phase correlation, and its score.

    The score is the correlation coefficient of the reference and the resampled matching
    over the pixels the matching image covers.
    """
    window = cv2.createHanningWindow(reference.shape[::-1], cv2.CV_64F)
    rotated = resample(matching, linear_only).astype(np.float64)
    (dx, dy), _ = cv2.phaseCorrelate(reference.astype(np.float64), rotated, window)
    # rotated(x) ~ reference(x - d): the matching pixel of x is A (x + d)
    matrix = linear_only.copy()
    matrix[:, 2] += linear_only[:, :2] @ np.array([dx, dy])
    return matrix, _score(reference, matching, matrix)


def _score(reference: np.ndarray, matching: np.ndarray, matrix: np.ndarray) -> float:
    h, w = reference.shape
    inside = cv2.warpAffine(np.ones((h, w), np.float32), matrix, (w, h),
                            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    if inside.sum() < 16:
        return -np.inf
    a = reference[inside].astype(np.float64)
    b = resample(matching, matrix)[inside].astype(np.float64)
    a, b = a - a.mean(), b - b.mean()
    denominator = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denominator) if denominator > 0 else -np.inf


def _rotation_scale(reference: np.ndarray, matching: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees clockwise) and scale of ``A`` from log-polar magnitude spectra."""
    h, w = reference.shape
    side = max(h, w)
    spectra = [_log_polar_spectrum(image, side) for image in (reference, matching)]
    (shift_radius, shift_angle), _ = cv2.phaseCorrelate(*spectra)
    # rows of the log-polar image: angle over 360 degrees; columns: log radius
    angle = 360.0 * shift_angle / spectra[0].shape[0]
    log_base = np.log(side / 2) / spectra[0].shape[1]
    # a rotation of the image by theta rotates its spectrum by theta; the matching is
    # the reference magnified by s (A scales by s), so its spectrum shrinks by s
    scale = float(np.exp(-shift_radius * log_base))
    return float(angle), scale


def _log_polar_spectrum(image: np.ndarray, side: int) -> np.ndarray:
    """The high-passed, centred magnitude spectrum of ``image`` in log-polar coordinates."""
    h, w = image.shape
    padded = np.zeros((side, side))
    padded[:h, :w] = image * cv2.createHanningWindow((w, h), cv2.CV_64F)
    magnitude = np.abs(np.fft.fftshift(np.fft.fft2(padded)))
    fy, fx = np.meshgrid(np.linspace(-0.5, 0.5, side), np.linspace(-0.5, 0.5, side),
                         indexing="ij")
    ring = np.cos(np.pi * fx) * np.cos(np.pi * fy)
    magnitude *= (1.0 - ring) * (2.0 - ring)  # Reddy & Chatterji's high-pass emphasis
    centre = (side / 2, side / 2)
    return cv2.warpPolar(np.log1p(magnitude), (side, POLAR_ANGLES), centre, side / 2,
                         cv2.INTER_LINEAR | cv2.WARP_POLAR_LOG)


def compose(matrix: np.ndarray, field: np.ndarray) -> np.ndarray:
    """The displacement of ``M`` for an elastic field found on ``M_pre = resample(M, A)``.

    With ``R(x) ~ M_pre(x + u(x)) = M(A (x + u(x)))``, the composed map is
    ``x -> A (x + u(x))`` and its displacement ``A (x + u(x)) - x``.

    Parameters
    ----------
    matrix : ndarray, shape (2, 3)
    field : ndarray, shape (H, W, 2)
        ``(dx, dy)`` px in the reference frame, of the pre-aligned pair.

    Returns
    -------
    ndarray, shape (H, W, 2), float32
    """
    h, w = field.shape[:2]
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
    px, py = gx + field[..., 0], gy + field[..., 1]
    a = np.asarray(matrix, dtype=np.float64)
    mx = a[0, 0] * px + a[0, 1] * py + a[0, 2]
    my = a[1, 0] * px + a[1, 1] * py + a[1, 2]
    return np.stack([mx - gx, my - gy], axis=-1).astype(np.float32)


def affine_field(matrix: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The displacement ``A x - x`` of a matrix on a grid, ``(H, W, 2)`` float32."""
    return compose(matrix, np.zeros(tuple(shape) + (2,), np.float32))
