"""Masks of the reference and matching images (elastix's fixed and moving masks).

A mask is a bool ``(H, W)`` array of its image, True inside. What lies outside
the masks must not influence the result inside. jacreg ensures this in three
places:

1. Before any preprocessing, every outside pixel of an image is replaced by
   the value of its nearest inside pixel (:func:`fill_outside`), so that the
   Perona–Malik diffusion, the blur passes, the pyramid's area averaging and
   the gradients only ever see values derived from inside pixels.
2. The forces come only from inside. Nodes whose original pixel lies outside
   the matching mask take no own step (they follow the regularization:
   :attr:`jacreg.core.objectives.NodeFeatures.passive`, and their information
   weight is 0); positions outside the reference mask exert no force: the
   reference gradient, its scale and its derivatives are 0 there
   (:func:`restrict_reference`), so neither the gradient cost nor the
   intensity terms pull a node there. The statistics of the ``mi`` and
   ``ncc`` similarity terms are taken over the nodes inside the matching mask
   whose positions read the inside of the reference mask (``s > 0`` there,
   :meth:`jacreg.core.similarity.SimilarityState.update`).
3. The metrics are computed over the reference mask only (:mod:`jacreg.result`).

Masks are resized to the downsampled levels by area averaging and a threshold
(:func:`level_mask`). A mask that is inside everywhere is the same as no mask
(``None``) and leaves every result bit for bit unchanged.
"""

from __future__ import annotations

import cv2
import numpy as np


def as_mask(mask: np.ndarray | None) -> np.ndarray | None:
    """``mask != 0`` as bool, or None when there is no mask or it is inside everywhere."""
    if mask is None:
        return None
    inside = np.asarray(mask) != 0
    return None if inside.all() else inside


def fill_outside(image: np.ndarray, inside: np.ndarray | None) -> np.ndarray:
    """``image`` with each outside pixel replaced by the value of its nearest inside pixel.

    Nearest by OpenCV's 5x5 chamfer approximation of the Euclidean distance
    (``cv2.distanceTransformWithLabels``): the pixel taken is at most about 4 % further
    than the nearest one, and is the nearest one for some 99 % of the pixels. It replaced
    scipy's exact transform, which a ``jacreg run`` imported for this alone (the
    rendering's fill of the uncovered pixels): about 0.3 s of a 2.4 s command at 256 px.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, C)
    inside : ndarray of bool, shape (H, W), or None
        True inside, at least one pixel; None returns ``image`` itself.

    Returns
    -------
    ndarray, shape of ``image``
        A new array (the input is not changed); the inside pixels keep their values.
        The filled values depend on the inside pixels only, so whatever lay
        outside cannot reach the preprocessing.
    """
    if inside is None:
        return image
    if not np.any(inside):
        raise ValueError("fill_outside: the mask has no inside pixel to fill from")
    # every outside pixel gets the label of its nearest inside pixel; the labels number
    # the inside pixels in raster order, as np.nonzero lists them
    _, labels = cv2.distanceTransformWithLabels(
        np.logical_not(inside).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    rows, cols = np.nonzero(inside)
    index = labels - 1
    return np.asarray(image)[rows[index], cols[index]]


def level_mask(inside: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """The mask on a level of ``shape`` (area-averaged, inside where at least half is).

    A level whose threshold would leave no pixel inside keeps every pixel that
    holds any inside part, so a small mask survives coarse levels.
    """
    if inside is None or inside.shape == tuple(shape):
        return inside
    fraction = cv2.resize(inside.astype(np.float32), (shape[1], shape[0]),
                          interpolation=cv2.INTER_AREA)
    level = fraction >= 0.5
    return level if level.any() else fraction > 0


def restrict_reference(values: np.ndarray, derivatives: np.ndarray,
                       inside: np.ndarray | None) -> None:
    """Zero the reference fields' gradient channels outside ``inside``, in place.

    ``values`` holds ``(G_x, G_y, R, s)`` and ``derivatives`` the gradients of
    ``G_x, G_y`` (:class:`jacreg.core.objectives.ReferenceFields`). With ``G``,
    ``s`` and their derivatives 0, a position outside the reference mask gives
    no gradient cost force and no intensity-term force (both are products with
    ``G`` or its derivatives), whatever the objective and similarity term. The
    intensity ``R`` is kept (it is the filled one, :func:`fill_outside`).
    """
    if inside is None:
        return
    outside = ~inside
    values[outside, 0] = 0.0
    values[outside, 1] = 0.0
    values[outside, 3] = 0.0
    derivatives[outside] = 0.0


def node_weights(inside: np.ndarray | None) -> np.ndarray | None:
    """float64 weights (1 inside, 0 outside) of the nodes in the similarity statistics."""
    return None if inside is None else inside.astype(np.float64)
