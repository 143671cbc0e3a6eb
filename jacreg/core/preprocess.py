"""Noise handling (METHOD section 1): Perona–Malik diffusion, then repeated 3x3 blur."""

from __future__ import annotations

import cv2
import numpy as np

from .settings import PreprocessSettings


def _edge_stop(magnitude: np.ndarray, conductance: float, function: str) -> np.ndarray:
    ratio_sq = (magnitude / conductance) ** 2
    if function == "exponential":
        return np.exp(-ratio_sq)
    return 1.0 / (1.0 + ratio_sq)


def relative_conductance(padded: np.ndarray, conductance: float) -> float:
    """ITK's effective conductance ``K_eff = sqrt(2) C rms`` of the image inside ``padded``.

    Parameters
    ----------
    padded : ndarray, shape (H + 2, W + 2)
        The current image with a one-pixel replicated border (ITK's zero-flux
        Neumann condition).
    conductance : float
        ITK's conductance parameter ``C`` (the thesis's "conductance 0.2").

    Returns
    -------
    float
        ``K_eff``, so that ``exp(-(s/K_eff)^2) = exp(-s^2 / (2 C^2 rms^2))``, the
        exponent of ITK's GradientNDAnisotropicDiffusionFunction. ``rms`` is the root
        mean square over all pixels of the central-difference gradient, with the
        border replicated (so one half-step at the border, not numpy's one-sided one),
        as ITK's ``CalculateAverageGradientMagnitudeSquared``.
    """
    grad_x = 0.5 * (padded[1:-1, 2:] - padded[1:-1, :-2])
    grad_y = 0.5 * (padded[2:, 1:-1] - padded[:-2, 1:-1])
    mean_square = float(np.mean(grad_x * grad_x + grad_y * grad_y))
    return float(np.sqrt(2.0 * mean_square)) * conductance


def perona_malik(
    image: np.ndarray,
    *,
    iterations: int,
    conductance: float = 0.2,
    dt: float = 0.2,
    function: str = "exponential",
    conductance_scale: str = "absolute",
) -> np.ndarray:
    """Perona–Malik anisotropic diffusion, explicit 4-neighbour scheme.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Gray image on the [0, 1] scale.
    iterations : int
        Number of explicit steps ``n``; 0 returns a copy.
    conductance : float
        ``K`` of the edge-stopping function ``g``. With ``conductance_scale='absolute'``
        it is an intensity step per pixel (0.2 keeps steps above about 0.2 as edges);
        with ``'relative'`` it is ITK's conductance parameter ``C``: the function uses
        ``K_eff = sqrt(2) C rms`` (:func:`relative_conductance`), recomputed each
        iteration, as ITK's GradientAnisotropicDiffusionImageFilter does.
    dt : float
        Time step, at most 0.25 for stability of the 4-neighbour scheme.
    function : {'exponential', 'rational'}
        ``g(s) = exp(-(s/K)^2)`` or ``g(s) = 1 / (1 + (s/K)^2)``.

    Returns
    -------
    ndarray, shape (H, W)
        The diffused image. The border is zero-flux (replicated).

    References
    ----------
    P. Perona and J. Malik, "Scale-space and edge detection using anisotropic
    diffusion", IEEE PAMI 12(7), 1990.
    """
    out = np.array(image, dtype=np.float64, copy=True)
    for _ in range(iterations):
        padded = np.pad(out, 1, mode="edge")
        # differences to the four neighbours; the replicated border gives zero flux
        diffs = (
            padded[:-2, 1:-1] - out,
            padded[2:, 1:-1] - out,
            padded[1:-1, :-2] - out,
            padded[1:-1, 2:] - out,
        )
        k = conductance
        if conductance_scale == "relative":
            k = relative_conductance(padded, conductance)
            if k == 0:  # a constant image: ITK leaves it as it is
                break
        flux = sum(_edge_stop(np.abs(d), k, function) * d for d in diffs)
        out += dt * flux
    return out


def gaussian_blur(image: np.ndarray, count: int) -> np.ndarray:
    """Apply a 3x3 Gaussian (OpenCV's sigma for ksize 3, border replicated) ``count`` times.

    ``count = 0`` returns the image unchanged (as a copy).
    """
    out = np.array(image, dtype=np.float64, copy=True)
    for _ in range(count):
        out = cv2.GaussianBlur(out, (3, 3), 0, borderType=cv2.BORDER_REPLICATE)
    return out


def _applies(apply_to: str, which: str) -> bool:
    return apply_to in ("both", which)


def diffuse_pair(
    reference: np.ndarray, matching: np.ndarray, config: PreprocessSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Perona–Malik step of the preprocessing, applied as ``apply_to`` says."""
    pm = config.perona_malik
    if pm.iterations == 0:
        return reference, matching
    kwargs = dict(
        iterations=pm.iterations,
        conductance=pm.conductance,
        dt=pm.dt,
        function=pm.function,
        conductance_scale=pm.conductance_scale,
    )
    ref = perona_malik(reference, **kwargs) if _applies(pm.apply_to, "reference") else reference
    mat = perona_malik(matching, **kwargs) if _applies(pm.apply_to, "matching") else matching
    return ref, mat


def blur_pair(
    reference: np.ndarray, matching: np.ndarray, count: int, apply_to: str
) -> tuple[np.ndarray, np.ndarray]:
    """Blur step of the preprocessing at blur count ``count``, applied as ``apply_to`` says."""
    ref = gaussian_blur(reference, count) if _applies(apply_to, "reference") else reference
    mat = gaussian_blur(matching, count) if _applies(apply_to, "matching") else matching
    return ref, mat
