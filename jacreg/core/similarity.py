"""Modality-independent similarity terms beside the SSD intensity term (issue 14).

The evaluation adds ``w * s_k(p)`` to every node's objective, ``w`` being
``optimize.intensity_weight``. With ``optimize.similarity: ssd`` (the default)
``s_k`` is today's ``(R(p) - M_k)^2``, computed inline in
:func:`jacreg.core.objectives.evaluate_rows`. The terms here replace it when the
two images show the scene in different contrasts:

- ``mi``: mutual information of the joint histogram of the warped reference
  ``W_k = R(p_k)`` and the nodes' own intensities ``M_k`` (all nodes of the
  level), a Parzen estimate with the linear (hat) kernel, as in Mattes et al.
  (2003) with a first-order B-spline. Its gradient is analytic;
- ``ncc``: local normalised cross-correlation squared (ANTs' CC, Avants et
  al. 2008) over a square window of radius ``optimize.ncc_radius`` around each
  node, with ANTs' gradient (the window's statistics held fixed); the square
  makes it invariant to the sign of the contrast.

Both are global or windowed statistics, so they are recomputed once per
iteration over the whole mesh (:meth:`SimilarityState.update`, called by
:func:`jacreg.core.objectives.evaluate`) and then read node by node in the
bands of the hot path (:meth:`SimilarityState.term`); the RK4 stages of one
iteration use the statistics of the iteration's start.

Units. Each term gives per node a cost ``s_k >= 0`` and its derivative
``ds/dW`` with respect to the node's warped intensity; the evaluation turns it
into a gradient ``w * ds/dW * grad R(p)``, like the SSD term's
``2 w (R - M) grad R``, so the conversion of ``w`` to a downsampled cycle is the
SSD term's (:meth:`jacreg.core.objectives.Objective.at_level`). The NCC window
is a length: its radius shrinks with the level (at least 1 px).

References
----------
Mattes, Haynor, Vesselle, Lewellen, Eubank (2003), PET-CT image registration in
the chest using free-form deformations, IEEE TMI 22(1).
Avants, Epstein, Grossman, Gee (2008), Symmetric diffeomorphic image
registration with cross-correlation, Medical Image Analysis 12(1).
"""

from __future__ import annotations

import cv2
import numpy as np

#: Floor of the probabilities inside logarithms (an empty bin is touched only with weight 0).
TINY = 1e-12

#: ``1 - cc^2`` of a window whose variance is below this (flat) counts as uncorrelated.
FLAT_VARIANCE = 1e-10


class SimilarityState:
    """A similarity term prepared for one cycle: the matching side fixed, the reference warped."""

    def update(self, warped: np.ndarray, inside: np.ndarray | None = None) -> None:
        """Recompute the statistics with the warped reference ``W = R(p)`` at every node.

        ``inside`` (bool (H, W), optional): the nodes whose position lies inside the
        reference mask; only they (and those of weight > 0) enter the statistics.
        """
        raise NotImplementedError

    def node_weights(self, inside: np.ndarray | None) -> np.ndarray | None:
        """The nodes' weights of one update: the matching mask's times ``inside``."""
        weights = getattr(self, "weights", None)
        if inside is None:
            return weights
        inside = inside.astype(np.float64)
        return inside if weights is None else inside * weights

    def term(self, rows: slice, warped: np.ndarray, direction_only: bool
             ) -> tuple[np.ndarray | None, np.ndarray]:
        """Per-node cost ``s_k`` (None when ``direction_only``) and ``ds_k/dW_k`` of ``rows``."""
        raise NotImplementedError


class Similarity:
    """A similarity term by its config name: :meth:`prepare` gives its per-cycle state."""

    def prepare(self, reference: np.ndarray, matching: np.ndarray, config,
                weights: np.ndarray | None = None) -> SimilarityState:
        """The state of one cycle; ``reference`` and ``matching`` are the cycle's images.

        ``weights`` (H, W) are the nodes' weights in the statistics (1 inside the
        matching mask, 0 outside: :mod:`jacreg.core.masks`); None: all nodes count.
        """
        raise NotImplementedError


# ---------------------------------------------------------------------------
# mutual information


def hat_weights(values: np.ndarray, low: float, high: float, bins: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Bin ``i`` and weight ``f`` of the hat kernel: ``1 - f`` on ``i``, ``f`` on ``i + 1``.

    ``values`` are mapped linearly from ``[low, high]`` onto the bin centres
    ``0 .. bins - 1`` (clipped), so ``0 <= i <= bins - 2``.
    """
    span = max(float(high - low), 1e-12)
    t = np.clip((np.asarray(values, np.float64) - low) * ((bins - 1) / span), 0.0, bins - 1)
    index = np.minimum(t.astype(np.intp), bins - 2)
    return index, t - index


def joint_histogram(w_index, w_frac, m_index, m_frac, bins: int,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Joint probability ``P(a, b)`` of the hat-kernel estimate, shape ``(bins, bins)``.

    ``weights`` (one per sample, optional) weight each sample's kernel (masks).
    """
    flat = (w_index * bins + m_index).ravel()
    wf, mf = w_frac.ravel(), m_frac.ravel()
    counts = np.zeros(bins * bins)
    for da, wa in ((0, 1.0 - wf), (1, wf)):  # the four corners of the kernel, whole-array
        for db, wb in ((0, 1.0 - mf), (1, mf)):
            corner = wa * wb if weights is None else wa * wb * weights.ravel()
            counts += np.bincount(flat + (da * bins + db), weights=corner,
                                  minlength=bins * bins)
    total = max(wf.size, 1) if weights is None else max(float(weights.sum()), 1e-12)
    return (counts / total).reshape(bins, bins)


def mutual_information(joint: np.ndarray) -> float:
    """``sum P log(P / (P_W P_M))`` of a joint probability table (nats)."""
    p_w, p_m = joint.sum(axis=1), joint.sum(axis=0)
    outer = p_w[:, None] * p_m[None, :]
    used = joint > 0
    return float(np.sum(joint[used] * np.log(joint[used] / outer[used])))


class MutualInformationState(SimilarityState):
    """Mutual information of ``(W_k, M_k)`` over the nodes, with its analytic gradient.

    The cost of node ``k`` is ``2 log(bins) - pmi_k`` (clipped at 0), the
    pointwise mutual information ``pmi_k = sum_ab hat hat log(P / (P_W P_M))``
    read with the node's kernel weights, so that the costs sum to
    ``N (2 log(bins) - MI)``. The derivative is that of the total:

        d(-N MI) / dW_k = -(1 / h) sum_b hat(M_k - b) [L(i + 1, b) - L(i, b)],
        L(a, b) = log P(a, b) - log P_W(a)

    with ``h`` the bin width and ``i`` the node's bin of ``W_k`` (the terms of
    ``d P log P`` that sum to zero drop out).
    """

    def __init__(self, reference: np.ndarray, matching: np.ndarray, bins: int,
                 weights: np.ndarray | None = None) -> None:
        self.bins = bins
        self.weights = weights  # nodes' weights in the histogram (None: all count)
        self.low, self.high = float(np.min(reference)), float(np.max(reference))
        self.width = max(self.high - self.low, 1e-12) / (bins - 1)  # h, intensity per bin
        m_low, m_high = float(np.min(matching)), float(np.max(matching))
        self.m_index, self.m_frac = hat_weights(matching, m_low, m_high, bins)
        self.shape = np.shape(matching)
        self.pointwise = self.slope = None
        self.value = 0.0

    def update(self, warped: np.ndarray, inside: np.ndarray | None = None) -> None:
        w_index, w_frac = hat_weights(warped, self.low, self.high, self.bins)
        joint = joint_histogram(w_index, w_frac, self.m_index, self.m_frac, self.bins,
                                self.node_weights(inside))
        self.value = mutual_information(joint)
        p_w, p_m = joint.sum(axis=1), joint.sum(axis=0)
        log_joint = np.log(np.maximum(joint, TINY))
        conditional = log_joint - np.log(np.maximum(p_w, TINY))[:, None]  # L(a, b)
        self.slope = (conditional[1:] - conditional[:-1]) / self.width  # (bins-1, bins)
        self.pointwise = conditional - np.log(np.maximum(p_m, TINY))[None, :]

    def term(self, rows, warped, direction_only):
        i, f = hat_weights(warped, self.low, self.high, self.bins)
        b, g = self.m_index[rows], self.m_frac[rows]
        # sum over the two bins b, b + 1 of the node's matching kernel
        slope = (1.0 - g) * self.slope[i, b] + g * self.slope[i, b + 1]
        derivative = np.negative(slope, dtype=np.float32)
        if direction_only:
            return None, derivative
        table = self.pointwise
        pmi = ((1 - f) * ((1 - g) * table[i, b] + g * table[i, b + 1])
               + f * ((1 - g) * table[i + 1, b] + g * table[i + 1, b + 1]))
        cost = np.maximum(2.0 * np.log(self.bins) - pmi, 0.0).astype(np.float32)
        return cost, derivative


class MutualInformation(Similarity):
    """``optimize.similarity: mi``: the histogram has ``optimize.mi_bins`` bins per image."""

    def prepare(self, reference, matching, config, weights=None):
        return MutualInformationState(reference, matching, int(getattr(config, "mi_bins", 16)),
                                      weights)


# ---------------------------------------------------------------------------
# local normalised cross-correlation


def window_mean(image: np.ndarray, radius: int, weights: np.ndarray | None = None
                ) -> np.ndarray:
    """Mean over the ``(2 radius + 1)^2`` window around every pixel (border reflected).

    With ``weights`` (H, W) the weighted mean (a normalised convolution: only the
    pixels of weight > 0 count; 0 where a window holds none of them).
    """
    side = 2 * radius + 1
    image = np.asarray(image, np.float64)
    if weights is None:
        return cv2.boxFilter(image, -1, (side, side), normalize=True,
                             borderType=cv2.BORDER_REFLECT)
    total = cv2.boxFilter(image * weights, -1, (side, side), normalize=True,
                          borderType=cv2.BORDER_REFLECT)
    norm = window_mean(weights, radius)
    return np.divide(total, norm, out=np.zeros_like(total), where=norm > 1e-12)


class CrossCorrelationState(SimilarityState):
    """Local ``cc^2 = <A, B>^2 / (<A, A> <B, B>)`` of the centred windows (A: warped, B: matching).

    Cost ``1 - cc_k^2`` per node; the derivative is ANTs' (window statistics
    held fixed, one window's share):

        d(1 - cc^2) / dW = -2 <A, B> / (<A, A> <B, B>) (B_k - <A, B> / <A, A> A_k)

    scaled by the window's pixel count so that it does not shrink with the radius.
    """

    def __init__(self, matching: np.ndarray, radius: int,
                 weights: np.ndarray | None = None) -> None:
        self.radius = max(1, int(radius))
        self.weights = weights  # nodes' weights in the windows (None: all count)
        self.matching = np.asarray(matching, np.float64)
        self.m_mean = window_mean(self.matching, self.radius, weights)
        self.m_var = np.maximum(window_mean(self.matching ** 2, self.radius, weights)
                                - self.m_mean ** 2, 0.0)
        self.cost = self.coefficient = self.ratio = self.w_mean = None

    def update(self, warped: np.ndarray, inside: np.ndarray | None = None) -> None:
        warped = np.asarray(warped, np.float64)
        r = self.radius
        weights = self.node_weights(inside)
        if inside is not None:  # the windows' members change with the positions
            self.m_mean = window_mean(self.matching, r, weights)
            self.m_var = np.maximum(window_mean(self.matching ** 2, r, weights)
                                    - self.m_mean ** 2, 0.0)
        w_mean = window_mean(warped, r, weights)
        w_var = np.maximum(window_mean(warped ** 2, r, weights) - w_mean ** 2, 0.0)
        cross = window_mean(warped * self.matching, r, weights) - w_mean * self.m_mean
        product = w_var * self.m_var
        usable = (w_var > FLAT_VARIANCE) & (self.m_var > FLAT_VARIANCE)
        safe = np.where(usable, product, 1.0)
        self.cost = np.where(usable, 1.0 - cross * cross / safe, 1.0).astype(np.float32)
        # mean-based statistics: the window sums are (2r + 1)^2 times these
        self.coefficient = np.where(usable, -2.0 * cross / safe, 0.0)
        self.ratio = np.where(usable, cross / np.where(usable, w_var, 1.0), 0.0)
        self.w_mean = w_mean

    def term(self, rows, warped, direction_only):
        a = np.asarray(warped, np.float64) - self.w_mean[rows]
        b = self.matching[rows] - self.m_mean[rows]
        derivative = (self.coefficient[rows] * (b - self.ratio[rows] * a)).astype(np.float32)
        return (None if direction_only else self.cost[rows]), derivative


class CrossCorrelation(Similarity):
    """``optimize.similarity: ncc``: windows of radius ``optimize.ncc_radius`` px."""

    def prepare(self, reference, matching, config, weights=None):
        return CrossCorrelationState(matching, int(getattr(config, "ncc_radius", 2)), weights)


#: The similarity terms by their config name (``optimize.similarity``); ``ssd`` is inline.
SIMILARITIES: dict[str, Similarity] = {
    "mi": MutualInformation(),
    "ncc": CrossCorrelation(),
}


def similarity_of(config) -> Similarity | None:
    """The :class:`Similarity` of ``config.similarity``, None for ``ssd`` (today's inline term).

    ``auto`` is decided per pair before the run (:mod:`jacreg.core.modality`,
    :func:`jacreg.methods.jacobian.resolve_similarity`); the core, which sees one
    level's arrays, reads an undecided ``auto`` as ``ssd``.
    """
    name = getattr(config, "similarity", "ssd")
    if name in ("ssd", "auto"):
        return None
    try:
        return SIMILARITIES[name]
    except KeyError:
        raise ValueError(f"unknown similarity {name!r}; one of ssd, "
                         f"{', '.join(SIMILARITIES)}") from None


class LazyState:
    """A cycle's similarity state, prepared on the first evaluation (which has both images).

    :func:`jacreg.core.objectives.node_features` sees only the matching image;
    the reference intensities arrive with the first :meth:`update`.
    """

    def __init__(self, similarity: Similarity, matching: np.ndarray, config,
                 weights: np.ndarray | None = None) -> None:
        self.similarity, self.matching, self.config = similarity, matching, config
        self.weights = weights  # nodes' weights (matching mask), see Similarity.prepare
        self.state: SimilarityState | None = None

    def update(self, reference: np.ndarray, warped: np.ndarray,
               inside: np.ndarray | None = None) -> None:
        """Prepare (once, from ``reference``) and recompute with ``warped`` (and ``inside``)."""
        if self.state is None:
            self.state = (self.similarity.prepare(reference, self.matching, self.config)
                          if self.weights is None else
                          self.similarity.prepare(reference, self.matching, self.config,
                                                  self.weights))
        if inside is None:
            self.state.update(warped)
        else:
            self.state.update(warped, inside)

    def term(self, rows, warped, direction_only):
        """See :meth:`SimilarityState.term`."""
        return self.state.term(rows, warped, direction_only)
