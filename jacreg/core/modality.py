"""Does the SSD intensity term fit a pair? ``optimize.similarity: auto`` (issue 14).

The SSD term ``(R(p) - M_k)^2`` assumes that the two images show the scene with
the same intensities. When they do, it is the most accurate term jacreg has;
when they do not (an inverted, remapped or other-channel image), it pulls every
node the wrong way. ``auto`` decides from the pair itself, before the run:

- **intensity mismatch**: the mean distance between the two images' quantile
  functions (the 1-Wasserstein distance of the two intensity distributions, the
  marginals of the joint histogram), in units of the reference's standard
  deviation. A motion moves content but keeps its intensities, so this is
  nearly 0 for any pair of one contrast, whatever the motion, and large for
  another contrast: measured on the samples after a 1 px blur, at most 0.064
  on the mono-modal pairs (0.047 without noise; Gaussian noise of 0.05 added
  to both images) and at least 0.55 on the multi-modal ones;
- **rank correlation** (Spearman) of the two blurred images: positive for one
  contrast (at least 0.23 on the mono-modal samples, noisy ones included), so
  that an image whose histogram is symmetric, inverted, is not taken for itself.

The SSD term is used when the mismatch is below :data:`MISMATCH_LIMIT` and the
correlation positive; otherwise the SSD term gives way to :data:`TWO_CONTRASTS`:
the contrast-invariant gradient-structure objective with a light mutual-information
term (contrast-independent too) and steps scaled by the cost gradient's strength.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Above this intensity mismatch (reference standard deviations) the SSD term does not fit.
MISMATCH_LIMIT = 0.2

#: Blur (px) of both images before the statistics: noise and aliasing weigh less.
STATISTICS_SIGMA = 1.0

#: Quantiles compared by :func:`intensity_mismatch`.
QUANTILES = np.linspace(0.0, 1.0, 101)

#: Pixels used for the rank correlation at most (a regular subsample of larger images).
RANK_PIXELS = 65536


@dataclass(frozen=True)
class ModalityCheck:
    """The figures behind the automatic choice and the choice itself."""

    mismatch: float
    correlation: float

    @property
    def same_contrast(self) -> bool:
        """True when the SSD intensity term fits the pair."""
        return self.mismatch < MISMATCH_LIMIT and self.correlation > 0.0


def _smoothed(image: np.ndarray) -> np.ndarray:
    """``image`` as float32, blurred by :data:`STATISTICS_SIGMA`."""
    return cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), STATISTICS_SIGMA)


def intensity_mismatch(reference: np.ndarray, matching: np.ndarray,
                       reference_mask: np.ndarray | None = None,
                       matching_mask: np.ndarray | None = None) -> float:
    """Mean ``|Q_R(q) - Q_M(q)|`` over the quantiles, divided by the reference's std.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        The pair (any scale, the same for both).
    reference_mask, matching_mask : ndarray of bool, shape (H, W), optional
        Each image's inside pixels (the run's masks): the distributions are taken there.

    Returns
    -------
    float
        0 for two images of one intensity distribution; a flat reference counts
        with a standard deviation of 1e-6.
    """
    ref, mat = _smoothed(reference), _smoothed(matching)
    ref = ref if reference_mask is None else ref[reference_mask]
    mat = mat if matching_mask is None else mat[matching_mask]
    distance = np.abs(np.quantile(ref, QUANTILES) - np.quantile(mat, QUANTILES)).mean()
    return float(distance / max(float(ref.std()), 1e-6))


def _ranks(values: np.ndarray) -> np.ndarray:
    """Ranks ``0 .. n - 1`` of a flat array (ties broken by position; blurred data has few)."""
    ranks = np.empty(values.size, np.float64)
    ranks[np.argsort(values, kind="stable")] = np.arange(values.size)
    return ranks


def rank_correlation(reference: np.ndarray, matching: np.ndarray,
                     mask: np.ndarray | None = None) -> float:
    """Spearman correlation of the two blurred images (0 when either is flat).

    Over the pixels of ``mask`` (bool, shape (H, W)) only, when given.
    """
    ref, mat = _smoothed(reference), _smoothed(matching)
    ref, mat = (ref.ravel(), mat.ravel()) if mask is None else (ref[mask], mat[mask])
    if ref.size == 0:
        return 0.0
    if np.ptp(ref) == 0 or np.ptp(mat) == 0:
        return 0.0
    stride = max(1, ref.size // RANK_PIXELS)
    ref, mat = _ranks(ref[::stride]), _ranks(mat[::stride])
    ref -= ref.mean()
    mat -= mat.mean()
    return float((ref * mat).sum() / np.sqrt((ref * ref).sum() * (mat * mat).sum()))


def check_modality(reference: np.ndarray, matching: np.ndarray,
                   reference_mask: np.ndarray | None = None,
                   matching_mask: np.ndarray | None = None) -> ModalityCheck:
    """The figures of :class:`ModalityCheck` for a pair (as it enters the elastic stage).

    With masks, only inside pixels count: the distributions each inside its own mask,
    the rank correlation over the pixels inside both (outside content, which a masked
    run ignores, must not decide the intensity term).
    """
    both = None
    if reference_mask is not None or matching_mask is not None:
        both = np.ones(np.shape(reference), bool)
        for mask in (reference_mask, matching_mask):
            if mask is not None:
                both &= mask
    return ModalityCheck(intensity_mismatch(reference, matching, reference_mask, matching_mask),
                         rank_correlation(reference, matching, both))


#: ``optimize`` keys that ``similarity: auto`` sets on a pair of different contrasts: the
#: SSD term replaced by a light mutual-information term (MI depends on no contrast, and
#: tells the true positions apart where the NGF cost alone barely does), the
#: contrast-invariant NGF (``eps`` relative to each image's mean gradient norm) with the
#: damping measured best for it, and steps that follow the cost gradient's strength (a
#: node's step ``h min(|grad c_k| / P50, 1)``, so that the weight sets the terms' balance
#: instead of only the direction). Measured on the 23 multi-modal pairs (README,
#: multi-modal): mean EPE ratio 0.501 -> 0.423, pairs above 0.5 11 -> 9, none new. The
#: weight 0.1 (0.03 before) with the blur count below: 23 pairs 0.381 -> 0.370 (none newly
#: above 0.5), 36 large-motion remapped pairs 0.213 -> 0.200, 8 at 256 px 0.269 -> 0.258;
#: 0.07 gives 0.373, 0.15 0.381 (the two-stain pair at 128 px 0.57 -> 0.75).
TWO_CONTRASTS: dict[str, object] = {
    "similarity": "mi",
    "intensity_weight": 0.1,
    "objective": "ngf-relative",
    "damping": 0.2,
    # steps h min(|grad c_k| / P50, 1): the defaults' step scale (auto: percentile in
    # global mode, unit in the local modes, whose regions one mesh-wide P would couple)
    "step_percentile": 50.0,
    "step": 0.4,
}


#: ``preprocess.blur.count`` of a pair of two contrasts when the config leaves it unset. The
#: schedule's most blurred cycles are where a contrast change misleads the MI term most (the
#: two-stain pair's error was made at blur 64 and never recovered). With the setting above,
#: 23 bundled multi-modal pairs: mean EPE ratio 0.423 (64) -> 0.379 (16), none newly above
#: 0.5; 36 large-motion ones (``samples/prealign`` remapped: 25-45 degree rotations and
#: scales, inverted / non-monotone / T2-like): 0.269 -> 0.213, worst 1.78 -> 1.07. Then 16
#: -> 5 (with the weight 0.1 above; the schedule runs blur 5, 1, 0: mean iterations 143 -> 87
#: on the 23): 23 pairs 0.370 -> 0.367, above 0.5 9 -> 8 (``128/elastic_t2bias`` 0.53 ->
#: 0.42), none new; 36 large-motion pairs 0.201 -> 0.192; 8 at 256 px 0.258 -> 0.252. The
#: ``elastic`` remaps at 128-256 px gain most (0.01-0.12; T2-like 0.53 / 0.51 -> 0.42 /
#: 0.39): their small motions are lost in the cycles at blur 16-8. The two-stain pair wants
#: more blur (64 / 128 / 256 px 0.73 / 0.57 / 0.71 -> 0.75 / 0.71 / 0.84). Blur 4 / 6 give
#: 0.368 / 0.367 on the 23, 7 gives 0.381 (stains 1.02 at 64 px); ``diverged`` fires on the
#: same pairs (the stains; 5 of the 36, whose errors are 0.01-1.0; 1 of them since the
#: counterpart rule of :func:`edge_agreement`).
TWO_CONTRASTS_BLUR = 5


#: ``optimize`` keys of the gradient-structure cost registering on its own: no intensity
#: term at all (weight exactly 0, ``ssd`` pinned so that no MI/NCC state runs), the
#: contrast-invariant NGF with a large edge eps (2x each image's mean gradient norm:
#: weak gradients, noise and texture count less against the strong edges, and the cost
#: grows smoothly with a misalignment instead of saturating at ``1 - cos^2``), a light
#: damping (nodes whose NGF cost is below 0.02 slow down) and the cost's slope by central
#: differences over one pixel. With :data:`GRADIENT_STRUCTURE_BLUR`, through the bench's
#: quality runs (mean EPE ratio): 21 mono-modal runs of record 0.116 -> 0.097 (demons
#: 0.112), 7 real-image runs 0.090 -> 0.072 (demons 0.078), 23 multi-modal 0.603 -> 0.464.
#: A plateau, not a peak: edge eps 1.5-3 x damping 0.01-0.04 all gave 0.093-0.106 and
#: 0.071-0.078. The absolute ``ngf`` eps of the defaults at 0.2 beat it on the phantom
#: pairs (0.093) but not on real images (0.27: its eps swamps their weaker gradients).
GRADIENT_STRUCTURE_ALONE: dict[str, object] = {
    "similarity": "ssd",
    "intensity_weight": 0.0,
    "objective": "ngf-relative",
    "edge_eps": 2.0,
    "damping": 0.02,
    "cost_gradient": "difference",
    # measured with unit steps of 0.25 px, pinned since the defaults moved to percentile
    # steps of 0.3 px: those give it 0.0987 / 0.0698 / 0.458 (record / real / multi)
    # against 0.0961 / 0.0715 / 0.461
    "step": 0.25,
    "step_scale": "unit",
}

#: ``preprocess.blur.count`` that goes with :data:`GRADIENT_STRUCTURE_ALONE`: the
#: default 64 gives 0.099 on the mono-modal runs but 0.765 on the multi-modal ones (the
#: two-stain pair 5.0 and 4.5: its error is made in the most blurred cycles, as with
#: :data:`TWO_CONTRASTS`).
GRADIENT_STRUCTURE_BLUR = 16

#: Blur (px) of both images before :func:`edge_agreement` (noise and aliasing weigh less).
ALIGNMENT_SIGMA = 1.0


def _gradient_terms(reference: np.ndarray, other: np.ndarray, mask: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``<gR, gO>^2``, ``|gR|^2`` and ``|gO|^2`` of the blurred images, over ``mask`` (flat)."""
    ref, oth = (cv2.GaussianBlur(np.asarray(im, np.float32), (0, 0), ALIGNMENT_SIGMA)
                for im in (reference, other))
    rx, ry = np.gradient(ref, axis=1), np.gradient(ref, axis=0)
    ox, oy = np.gradient(oth, axis=1), np.gradient(oth, axis=0)
    inner = (rx * ox + ry * oy) ** 2
    ref_norm, oth_norm = rx * rx + ry * ry, ox * ox + oy * oy
    if mask is not None:
        return inner[mask], ref_norm[mask], oth_norm[mask]
    return inner.ravel(), ref_norm.ravel(), oth_norm.ravel()


#: The soft floor of :func:`edge_agreement`'s counterpart share: a gradient counts as an
#: edge by ``|g|^2 / (|g|^2 + eps^2)``, ``eps`` this fraction of the image's mean gradient
#: norm (over the mask). A plateau, measured on the images of ``docs/diverged_measure.py``'s
#: 185 runs: the smallest share of a run of EPE ratio below 0.3 minus the largest of an
#: unrelated pair is 0.111 / 0.103 / 0.088 / 0.070 for 0.25 / 0.35 / 0.5 / 0.7.
COUNTERPART_EPS = 0.5


def edge_agreement(reference: np.ndarray, other: np.ndarray,
                   mask: np.ndarray | None = None) -> tuple[float, float]:
    """How parallel the two images' edges run, and the share of each one's edges the other shares.

    The alignment ``sum <gR, gO>^2 / sum |gR|^2 |gO|^2`` is the gradient-weighted
    mean of ``cos^2`` of the angle between the two gradients (both images blurred
    by :data:`ALIGNMENT_SIGMA`): 1 where every edge of one runs along an edge of
    the other, whatever the contrasts (sign and scale of either image drop out).
    It weighs every pixel by ``|gR|^2 |gO|^2``, so edges of one image
    where the other is flat do not count: a warp that slides some edges of a
    textured image onto the few edges of an unrelated smooth one raises it to
    about 0.9, as high as a well registered pair of a non-monotone contrast
    whose remap folds or flattens some edges. The counterpart share tells the
    two apart: of the edge energy of ``R``, the part with a parallel edge in
    ``O``, ``sum <gR, gO>^2 / (|gO|^2 + eps_O^2) / sum |gR|^2`` (``eps_O`` is
    :data:`COUNTERPART_EPS` times ``O``'s mean gradient norm: a weak gradient
    counts as half an edge or less), the same from ``O`` to ``R``, and the
    smaller of the two. The textured image's edges that were left where the
    other image is flat have no counterpart; an image in another contrast
    keeps most of its edges where the scene has them.

    Parameters
    ----------
    reference, other : ndarray, shape (H, W)
    mask : ndarray of bool, shape (H, W), optional
        The pixels counted.

    Returns
    -------
    alignment, counterpart : float
        The alignment is NaN when the two images share no gradient (nothing to
        judge); both are NaN when either image has no gradient on the mask. The
        counterpart share is in [0, 1] (1 only for images whose edges are all
        strong and parallel).
    """
    inner, ref_norm, oth_norm = _gradient_terms(reference, other, mask)
    shared = float((ref_norm * oth_norm).sum(dtype=np.float64))
    alignment = float(inner.sum(dtype=np.float64)) / shared if shared > 1e-20 else float("nan")
    ref_total = float(ref_norm.sum(dtype=np.float64))
    oth_total = float(oth_norm.sum(dtype=np.float64))
    if ref_total <= 1e-20 or oth_total <= 1e-20:
        return alignment, float("nan")
    ref_eps = COUNTERPART_EPS * float(np.sqrt(ref_norm).mean(dtype=np.float64))
    oth_eps = COUNTERPART_EPS * float(np.sqrt(oth_norm).mean(dtype=np.float64))
    ref_share = float((inner / (oth_norm + oth_eps ** 2)).sum(dtype=np.float64)) / ref_total
    oth_share = float((inner / (ref_norm + ref_eps ** 2)).sum(dtype=np.float64)) / oth_total
    return alignment, min(ref_share, oth_share)


#: Bins of the matching image's intensities in :func:`contrast_mapped` (16: at 32 px a
#: bin still holds about 64 pixels of the 1024).
CONTRAST_MAP_BINS = 16

#: :func:`contrast_mapped` gives up below this explained fraction of the reference's
#: variance. On the bundled multi-modal samples (32-128 px) the map explains 0.69-0.96 of
#: it, on the two-stain pair 0.05-0.09: there one stain's intensity says little about the
#: other's, and the mapped image would be nearly flat.
CONTRAST_MAP_MIN_EXPLAINED = 0.5

#: :func:`contrast_mapped` gives up on fewer pixels than this (32 per bin): on a handful of
#: pixels 16 bin means "explain" most of any image's variance (4 x 4 noise passed the
#: explained-fraction test 88 % of the time, 8 x 8 unrelated smooth images 57 %).
CONTRAST_MAP_MIN_PIXELS = 32 * CONTRAST_MAP_BINS


def contrast_mapped(reference: np.ndarray, matching: np.ndarray,
                    reference_mask: np.ndarray | None = None,
                    matching_mask: np.ndarray | None = None) -> np.ndarray | None:
    """``matching`` in the reference's contrast: each intensity ``m`` becomes ``E[R | M = m]``.

    The conditional mean of the reference per bin of the matching intensities
    (:data:`CONTRAST_MAP_BINS`, both images blurred by :data:`STATISTICS_SIGMA`, the
    pixels as they lie, so it is estimated best on a pair that is not far from
    aligned), applied to the unblurred matching image, linear between the bins'
    centres. It undoes an inversion, and a non-monotone remapping where that is
    one-to-one, well enough for the intensity-based estimator (ECC) and the
    pre-alignment guard, which judge a model on the two images' intensities and
    gradients: a non-monotone contrast gives the two images edges of opposite sign
    at one place and none at another.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        The pair (float, one scale for both).
    reference_mask, matching_mask : ndarray of bool, shape (H, W), optional
        Only the pixels inside both count for the statistics.

    Returns
    -------
    ndarray, shape (H, W), float64, or None
        The mapped matching image; None when the map explains less than
        :data:`CONTRAST_MAP_MIN_EXPLAINED` of the reference's variance, when fewer
        than :data:`CONTRAST_MAP_MIN_PIXELS` pixels count, or when either image is
        flat, so that a poor map never replaces the image.
    """
    ref, mat = _smoothed(reference), _smoothed(matching)
    inside = np.ones(ref.shape, bool)
    for mask in (reference_mask, matching_mask):
        if mask is not None:
            inside &= mask
    ref, mat = ref[inside].astype(np.float64), mat[inside].astype(np.float64)
    if ref.size < CONTRAST_MAP_MIN_PIXELS or np.ptp(mat) == 0 or ref.var() <= 0:
        return None
    low, high = float(mat.min()), float(mat.max())
    width = (high - low) / CONTRAST_MAP_BINS
    index = np.minimum(((mat - low) / width).astype(np.intp), CONTRAST_MAP_BINS - 1)
    counts = np.bincount(index, minlength=CONTRAST_MAP_BINS)
    sums = np.bincount(index, weights=ref, minlength=CONTRAST_MAP_BINS)
    filled = counts > 0
    means = sums[filled] / counts[filled]
    explained = 1.0 - float(((ref - (sums / np.maximum(counts, 1))[index]) ** 2).mean()
                            / ref.var())
    if explained < CONTRAST_MAP_MIN_EXPLAINED:
        return None
    centres = low + (np.arange(CONTRAST_MAP_BINS) + 0.5) * width
    return np.interp(np.asarray(matching, np.float64), centres[filled], means)
