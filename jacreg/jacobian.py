"""The Jacobian (determinant) field and the per-node cost it defines (METHOD section 2).

For node ``k`` at position ``p`` the thesis's cost is ``|d_k(p)|`` with

    d_k(p) = R_x(p) * gM_k,y - R_y(p) * gM_k,x

where ``∇R(p)`` is bilinearly interpolated and ``gM_k = ∇M(x_k)`` is read once
per cycle at the node's original pixel. The same machinery evaluates the two
alternatives of METHOD section 9: the determinant of edge-normalised gradients
and a normalised-gradient-field cost (``1 - cos^2``, see :func:`ngf_factors`).

Gradients are central differences (``numpy.gradient``) in per-pixel units, or
forward differences with ``optimize.gradient: forward`` (the thesis preset); the
derivatives of the reference's gradient field are central differences of it
either way.
Interpolation is ``cv2.remap`` (bilinear, border replicated) of four-channel
stacks: for 1, 3 and 4 channels OpenCV interpolates float maps in floating point
(for 2 or 6 channels it would round the sub-pixel weights to 1/32 px).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from .config import OptimizeConfig

#: Objectives that are a (signed) determinant; their nullset decomposes the image.
DETERMINANT_OBJECTIVES = ("determinant", "normalized-determinant")


def image_gradient(image: np.ndarray, scheme: str = "central") -> tuple[np.ndarray, np.ndarray]:
    """Gradient ``(I_x, I_y)`` in intensity per pixel.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Gray image.
    scheme : {'central', 'forward'}
        ``'central'``: central differences, one-sided at the border (``numpy.gradient``).
        ``'forward'``: ``I(x + 1) - I(x)``, zero on the last column (``I_x``) and the
        last row (``I_y``), where the forward neighbour is missing; the thesis's
        gradients, which reach ``255 sqrt(2)`` on 8-bit images (METHOD section 2).

    Returns
    -------
    grad_x, grad_y : ndarray, shape (H, W), float64
    """
    image = np.asarray(image, dtype=np.float64)
    if scheme == "forward":
        grad_x, grad_y = np.zeros_like(image), np.zeros_like(image)
        np.subtract(image[:, 1:], image[:, :-1], out=grad_x[:, :-1])
        np.subtract(image[1:], image[:-1], out=grad_y[:-1])
        return grad_x, grad_y
    grad_y, grad_x = np.gradient(image)
    return grad_x, grad_y


def edge_normalize(
    grad_x: np.ndarray, grad_y: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Edge-normalised gradient ``g / sqrt(|g|^2 + eps^2)`` (length < 1, ~0 on plateaus)."""
    norm = np.sqrt(grad_x * grad_x + grad_y * grad_y + eps * eps)
    return grad_x / norm, grad_y / norm


def determinant_map(
    ref_grad: tuple[np.ndarray, np.ndarray], mat_grad: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Jacobian distribution ``d(x) = R_x M_y - R_y M_x`` on the pixel grid."""
    return ref_grad[0] * mat_grad[1] - ref_grad[1] * mat_grad[0]


@dataclass(frozen=True)
class ReferenceFields:
    """Reference-side fields of one cycle, in two four-channel stacks for ``cv2.remap``.

    OpenCV interpolates four interleaved float32 channels in one vectorised pass
    (faster than one channel, and far faster than nine), so the eight fields
    the objectives need are grouped by four:

    - ``values``: ``(G_x, G_y, R, s)``: the objective's reference gradient ``G``
      (raw or edge-normalised), the intensity, and the scale ``s`` with
      ``grad R = s G`` (1 for the raw gradient, ``sqrt(|grad R|^2 + eps^2)`` for
      the edge-normalised one), so the raw gradient needs no channels of its own;
    - ``jacobian``: ``(dG_x/dx, dG_x/dy, dG_y/dx, dG_y/dy)``, i.e. the gradients
      of ``G_x`` and ``G_y`` as complex numbers ``grad G_x``, ``grad G_y``.
    """

    values: np.ndarray  # (H, W, 4) float32
    jacobian: np.ndarray  # (H, W, 4) float32


@dataclass(frozen=True)
class NodeFeatures:
    """Matching-side data of every node, read at its original pixel."""

    m_x: np.ndarray  # objective's matching gradient, x component (H, W) float32
    m_y: np.ndarray
    value: np.ndarray  # preprocessed matching intensity M(x_k)
    grad_norm: np.ndarray  # |∇M(x_k)| of the raw gradient (information weight)
    information_scale: float = 1.0  # factor on |gM| / |d| (downsampled levels: jacreg.levels)

    @cached_property
    def m_conj(self) -> np.ndarray:
        """``m_x - i m_y`` as complex64: ``G conj(m) = (G . m) - i d`` in one multiplication."""
        m_conj = np.empty(self.m_x.shape, dtype=np.complex64)
        m_conj.real, m_conj.imag = self.m_x, -self.m_y
        return m_conj


@dataclass
class Evaluation:
    """The objective at the nodes' current positions."""

    det: np.ndarray | None  # signed determinant d_k(p_k) (None for a direction-only call)
    cost: np.ndarray | None  # per-node cost (|d| for the determinant objectives)
    direction: np.ndarray  # (H, W, 2) unit descent direction, 0 where undefined
    free: np.ndarray | None  # bool (H, W): nodes exempt from own motion (plateaus), or None


def objective_gradient(
    image: np.ndarray, config: OptimizeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(I_x, I_y, G_x, G_y)``: the raw gradient and the one the objective uses.

    ``G`` is the raw gradient for the thesis's determinant, the edge-normalised
    one for the normalised determinant and the NGF cost.
    """
    raw_x, raw_y = image_gradient(image, config.gradient)
    if config.objective == "determinant":
        return raw_x, raw_y, raw_x, raw_y
    return (raw_x, raw_y, *edge_normalize(raw_x, raw_y, config.edge_eps))


def reference_fields(reference: np.ndarray, config: OptimizeConfig) -> ReferenceFields:
    """Precompute the reference fields the objective samples at sub-pixel positions.

    The float32 stacks are filled one channel at a time, so no float64 copy of
    a whole stack is ever held.
    """
    ref_x, ref_y, g_x, g_y = objective_gradient(reference, config)
    values = np.empty((*reference.shape, 4), dtype=np.float32)
    values[..., 0], values[..., 1], values[..., 2] = g_x, g_y, reference
    if config.objective == "determinant":
        values[..., 3] = 1.0
    else:
        values[..., 3] = np.sqrt(ref_x * ref_x + ref_y * ref_y + config.edge_eps ** 2)
    jacobian = np.empty_like(values)
    jacobian[..., 1], jacobian[..., 0] = np.gradient(g_x)  # d/dy, d/dx
    jacobian[..., 3], jacobian[..., 2] = np.gradient(g_y)
    return ReferenceFields(values, jacobian)


#: ``w_info = |gM| / |d|`` in 8-bit units relative to the [0, 1] scale: ``|gM|`` grows
#: by 255 and the determinant by ``255^2``, so the weight shrinks by 255.
EIGHT_BIT_INFORMATION = 1.0 / 255.0


def node_features(matching: np.ndarray, config: OptimizeConfig,
                  information_scale: float = 1.0) -> NodeFeatures:
    """Read every node's matching gradient (and intensity) at its original pixel.

    ``information_scale`` is the level's factor on ``w_info`` (:mod:`jacreg.levels`);
    with ``regularization.information_unit: 8-bit`` (the thesis preset) it is
    multiplied by :data:`EIGHT_BIT_INFORMATION`, so ``w_info`` is the thesis's.
    """
    if config.regularization.information_unit == "8-bit":
        information_scale = information_scale * EIGHT_BIT_INFORMATION
    mat_x, mat_y, m_x, m_y = objective_gradient(matching, config)
    return NodeFeatures(
        m_x=m_x.astype(np.float32),
        m_y=m_y.astype(np.float32),
        value=np.asarray(matching, dtype=np.float32),
        grad_norm=np.hypot(mat_x, mat_y).astype(np.float32),
        information_scale=information_scale,
    )


def sample(fields: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Bilinear samples of a ``(H, W, C)`` field at ``(H, W, 2)`` positions (x, y)."""
    # a two-channel float map is what remap reads natively: no copies of x and y
    return cv2.remap(
        fields,
        np.ascontiguousarray(positions, dtype=np.float32),
        None,
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def as_complex(vectors: np.ndarray) -> np.ndarray:
    """View ``(H, W, 2)`` float32 (x, y) as ``(H, W)`` complex64 ``x + iy`` (no copy)."""
    if vectors.dtype != np.float32 or vectors.shape[-1:] != (2,):
        # a view reinterprets bytes: any other dtype or layout would give garbage
        raise TypeError(f"expected (..., 2) float32 vectors, got {vectors.dtype} "
                        f"{vectors.shape}")
    return vectors.view(np.complex64)[..., 0]


def as_vectors(values: np.ndarray) -> np.ndarray:
    """View an ``(H, W)`` complex64 array as ``(H, W, 2)`` float32 (x, y) (no copy)."""
    return values[..., None].view(np.float32)


#: Nodes per band of the banded evaluation: a band's temporaries (about 100 bytes
#: per node) then stay in the core's cache instead of streaming through memory.
BAND_NODES = 1 << 15


def row_bands(shape: tuple[int, int]) -> list[slice]:
    """Consecutive row slices of about :data:`BAND_NODES` nodes covering ``shape``."""
    rows = max(1, BAND_NODES // max(1, shape[1]))
    return [slice(start, min(start + rows, shape[0])) for start in range(0, shape[0], rows)]


def evaluate(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    config: OptimizeConfig,
    *,
    direction_only: bool = False,
) -> Evaluation:
    """Cost, signed determinant and unit descent direction of every node at ``positions``.

    The descent direction is ``-∇_p c / |∇_p c|`` (zero where the gradient is ~0),
    so that the RK4 step length ``h`` is a length in pixels (METHOD section 3).
    ``direction_only`` skips the cost and determinant where the caller needs
    only the direction. Nodes are evaluated in bands of rows (:func:`row_bands`);
    see :func:`evaluate_rows` for the arithmetic.
    """
    shape = positions.shape[:2]
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    direction = np.empty((*shape, 2), dtype=np.float32)
    det = cost = free = None
    for rows in row_bands(shape):
        part = evaluate_rows(fields, nodes, rows, positions[rows], config,
                             direction_only=direction_only)
        direction[rows] = as_vectors(part.direction)
        if part.det is not None:
            det = np.empty(shape, np.float32) if det is None else det
            det[rows] = part.det
        if part.cost is not None:
            cost = np.empty(shape, np.float32) if cost is None else cost
            cost[rows] = part.cost
        if part.free is not None:
            free = np.zeros(shape, bool) if free is None else free
            free[rows] = part.free
    return Evaluation(det=det, cost=cost, direction=direction, free=free)


#: Relative rounding error of the float32 determinant G_y m_x - G_x m_y (a few ulps of |G||m|).
DET_NOISE = np.float32(4.0 * np.finfo(np.float32).eps)


def _rounded_to_zero(det: np.ndarray, product: np.ndarray) -> np.ndarray:
    """``det`` with the values below their own rounding error set to exactly 0, in place.

    For parallel gradients (identical images at the identity) the float32
    determinant is rounding noise of the size of ``eps |G||m|``, of random sign.
    Its sign would turn the unit descent direction on full, and the damping
    ``|d| / d_ref`` is too weak to stop that noise from growing across the
    nullset's kink, so a node on its optimum would start to drift.
    """
    noise = np.abs(product)
    noise *= DET_NOISE
    np.copyto(det, np.float32(0.0), where=np.abs(det) <= noise)
    return det


#: delta of the NGF cost, on the squared length scale of edge-normalised gradients (< 1):
#: nodes where both gradients are much weaker than sqrt(delta) neither pull nor cost much.
#: 0.2 measured best of 0.001-1 on the 32/64 px samples (mean EPE ratio).
NGF_DELTA = np.float32(0.2)


def ngf_factors(gradient: np.ndarray, m_x: np.ndarray, m_y: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NGF cost ``c`` and the factors ``a, b`` of its gradient ``a grad G_x + b grad G_y``.

    With ``u = G - m`` and ``w = G + m`` (edge-normalised gradients ``G`` of the
    reference at ``p`` (complex) and ``m`` of the node)

        c = |u|^2 |w|^2 / (|G|^2 + |m|^2 + delta)^2

    which is ``1 - cos^2`` of the angle for strong gradients of equal length,
    0 for ``G = ±m`` (so sign-invariant), and high (``|m|^4 / (|m|^2 + delta)^2``)
    for an edge of either image on a plateau of the other. Unlike ``1 - (G . m)^2``
    its minimum over ``p`` is at ``G = ±m`` exactly: the gradient carries a factor
    ``|u|`` or ``|w|``, so a node whose reference gradient equals its own (identical
    images) does not move, where ``1 - (G . m)^2`` pulls it toward stronger edges.
    """
    u_x, u_y = gradient.real - m_x, gradient.imag - m_y
    w_x, w_y = gradient.real + m_x, gradient.imag + m_y
    uu = u_x * u_x + u_y * u_y
    ww = w_x * w_x + w_y * w_y
    inverse = np.float32(2.0) / (uu + ww + np.float32(2.0) * NGF_DELTA)  # 1 / n
    cost = uu * ww * inverse * inverse
    # grad c = (|w|^2 grad |u|^2 + |u|^2 grad |w|^2) / n^2 - 2 c grad n / n,
    # grad |u|^2 = 2 (u_x grad G_x + u_y grad G_y), grad n = 2 (G_x grad G_x + G_y grad G_y)
    square = np.float32(2.0) * inverse * inverse
    pull = np.float32(4.0) * cost * inverse
    factor_a = square * (ww * u_x + uu * w_x) - pull * gradient.real
    factor_b = square * (ww * u_y + uu * w_y) - pull * gradient.imag
    return cost, factor_a, factor_b


def evaluate_rows(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    rows: slice,
    positions: np.ndarray,
    config: OptimizeConfig,
    *,
    direction_only: bool = False,
) -> Evaluation:
    """:func:`evaluate` for the nodes of ``rows`` only, at their ``positions`` (a band).

    The direction is returned as complex ``x + iy`` (``(h, W)`` complex64).
    Every pass over the nodes costs memory bandwidth, which is what bounds this
    function, so 2-vectors are handled as complex numbers: numpy then runs each
    vector operation as one pass over contiguous arrays rather than many short
    loops over a trailing axis of length 2.
    """
    values = sample(fields.values, positions)  # (h, W, 4): G_x, G_y, R, s
    jac = sample(fields.jacobian, positions).view(np.complex64)  # (h, W, 2): grad G_x, G_y
    gradient = values.view(np.complex64)[..., 0]  # G = G_x + i G_y
    m_x, m_y = nodes.m_x[rows], nodes.m_y[rows]
    # G conj(m) = (G . m) + i (G_y m_x - G_x m_y) = dot - i det
    product = gradient * nodes.m_conj[rows]
    determinant = config.objective in DETERMINANT_OBJECTIVES
    det = cost = None
    if determinant or not direction_only:
        det = _rounded_to_zero(np.negative(product.imag), product)
    # the cost gradient is a grad G_x + b grad G_y (+ the intensity term): per-node real
    # factors a, b, so that each complex vector is touched once
    if determinant:  # grad |d| = sign(d) (m_y grad G_x - m_x grad G_y)
        sign = np.sign(det)
        if not direction_only:
            cost = np.abs(det)
        factor_a, factor_b = sign * m_y, sign * m_x
        np.negative(factor_b, out=factor_b)
    else:  # ngf: see ngf_factors
        ngf_cost, factor_a, factor_b = ngf_factors(gradient, m_x, m_y)
        if not direction_only:
            cost = ngf_cost
    grad = jac[..., 0] * factor_a
    grad += jac[..., 1] * factor_b
    free = None
    scale = values[..., 3]
    if config.intensity_weight > 0:  # + w (R - M)^2, gradient 2 w (R - M) s G
        weight = np.float32(config.intensity_weight)
        residual = np.subtract(values[..., 2], nodes.value[rows])
        if not direction_only:
            cost += weight * residual * residual
        residual *= 2 * weight
        residual *= scale
        grad += gradient * residual
    if config.plateau_threshold > 0:
        raw_norm = np.abs(gradient)
        raw_norm *= scale
        free = ((raw_norm < config.plateau_threshold)
                | (nodes.grad_norm[rows] < config.plateau_threshold))
    # unit direction -grad / |grad|, zero where |grad| is ~0
    norm = np.abs(grad)
    tiny = np.float32(1e-12)
    inverse = np.divide(np.float32(-1.0), norm, out=np.zeros_like(norm), where=norm > tiny)
    if free is not None:
        inverse[free] = 0.0
    direction = np.multiply(grad, inverse, out=grad)
    return Evaluation(det=det, cost=cost, direction=direction, free=free)
