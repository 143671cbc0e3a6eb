"""The Jacobian (determinant) field and the per-node cost it defines (METHOD section 2).

For node ``k`` at position ``p`` the thesis's cost is ``|d_k(p)|`` with

    d_k(p) = R_x(p) * gM_k,y - R_y(p) * gM_k,x

where ``∇R(p)`` is bilinearly interpolated and ``gM_k = ∇M(x_k)`` is read once
per cycle at the node's original pixel. The same machinery evaluates the two
alternatives of METHOD section 9: the determinant of edge-normalised gradients
and the normalised-gradient-field cost ``1 - cos_eps^2``.

Gradients are central differences (``numpy.gradient``) in per-pixel units; the
derivatives of the reference's gradient field are central differences of it.
Interpolation is ``cv2.remap`` (bilinear, border replicated), which quantises
sub-pixel weights to 1/32 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import OptimizeConfig

#: Objectives that are a (signed) determinant; their nullset decomposes the image.
DETERMINANT_OBJECTIVES = ("determinant", "normalized-determinant")


def image_gradient(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradient ``(I_x, I_y)`` in intensity per pixel (one-sided at borders)."""
    grad_y, grad_x = np.gradient(np.asarray(image, dtype=np.float64))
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
    """Reference-side fields of one cycle, stacked for a single ``cv2.remap``.

    ``stack`` holds ``(G_x, G_y, dG_x/dx, dG_x/dy, dG_y/dx, dG_y/dy)`` where ``G``
    is the objective's reference gradient (raw or edge-normalised), followed by
    the channels only some settings need, named in ``extra`` (``R``, ``R_x``,
    ``R_y`` for the intensity term, ``|grad R|`` for plateau handling).
    """

    stack: np.ndarray  # (H, W, 6 + len(extra)) float32
    extra: tuple[str, ...]


@dataclass(frozen=True)
class NodeFeatures:
    """Matching-side data of every node, read at its original pixel."""

    m_x: np.ndarray  # objective's matching gradient, x component (H, W) float32
    m_y: np.ndarray
    value: np.ndarray  # preprocessed matching intensity M(x_k)
    grad_norm: np.ndarray  # |∇M(x_k)| of the raw gradient (information weight)


@dataclass
class Evaluation:
    """The objective at the nodes' current positions."""

    det: np.ndarray  # signed determinant d_k(p_k) (of the objective's gradients)
    cost: np.ndarray  # per-node cost (|d| for the determinant objectives)
    direction: np.ndarray  # (H, W, 2) unit descent direction, 0 where undefined
    free: np.ndarray | None  # bool (H, W): nodes exempt from own motion (plateaus), or None


def objective_gradient(
    image: np.ndarray, config: OptimizeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(I_x, I_y, G_x, G_y)``: the raw gradient and the one the objective uses.

    ``G`` is the raw gradient for the thesis's determinant, the edge-normalised
    one for the normalised determinant and the NGF cost.
    """
    raw_x, raw_y = image_gradient(image)
    if config.objective == "determinant":
        return raw_x, raw_y, raw_x, raw_y
    return (raw_x, raw_y, *edge_normalize(raw_x, raw_y, config.edge_eps))


def reference_fields(reference: np.ndarray, config: OptimizeConfig) -> ReferenceFields:
    """Precompute the reference fields the objective samples at sub-pixel positions.

    The float32 stack is filled one channel at a time, so no float64 copy of
    the whole stack is ever held.
    """
    ref_x, ref_y, g_x, g_y = objective_gradient(reference, config)
    extra: list[str] = []
    if config.intensity_weight > 0:
        extra += ["R", "R_x", "R_y"]
    if config.plateau_threshold > 0:
        extra.append("|grad R|")
    stack = np.empty((*reference.shape, 6 + len(extra)), dtype=np.float32)
    stack[..., 0], stack[..., 1] = g_x, g_y
    stack[..., 3], stack[..., 2] = np.gradient(g_x)  # d/dy, d/dx
    stack[..., 5], stack[..., 4] = np.gradient(g_y)
    channel = 6
    if config.intensity_weight > 0:
        stack[..., 6], stack[..., 7], stack[..., 8] = reference, ref_x, ref_y
        channel = 9
    if config.plateau_threshold > 0:
        stack[..., channel] = np.hypot(ref_x, ref_y)
    return ReferenceFields(stack, tuple(extra))


def node_features(matching: np.ndarray, config: OptimizeConfig) -> NodeFeatures:
    """Read every node's matching gradient (and intensity) at its original pixel."""
    mat_x, mat_y, m_x, m_y = objective_gradient(matching, config)
    return NodeFeatures(
        m_x=m_x.astype(np.float32),
        m_y=m_y.astype(np.float32),
        value=np.asarray(matching, dtype=np.float32),
        grad_norm=np.hypot(mat_x, mat_y).astype(np.float32),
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


def evaluate(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    config: OptimizeConfig,
) -> Evaluation:
    """Cost, signed determinant and unit descent direction of every node at ``positions``.

    The descent direction is ``-∇_p c / |∇_p c|`` (zero where the gradient is ~0),
    so that the RK4 step length ``h`` is a length in pixels (METHOD section 3).
    """
    # the sampled channels are fresh arrays: they double as scratch buffers below
    sampled = cv2.split(sample(fields.stack, positions))
    g_x, g_y, gxx, gxy, gyx, gyy = sampled[:6]
    extra = dict(zip(fields.extra, sampled[6:], strict=True))
    m_x, m_y = nodes.m_x, nodes.m_y
    det = g_x * m_y
    det -= g_y * m_x
    if config.objective in DETERMINANT_OBJECTIVES:
        # grad_x = sign (gxx m_y - gyx m_x), grad_y = sign (gxy m_y - gyy m_x)
        sign = np.sign(det)
        cost = np.abs(det)
        grad_x, grad_y = gxx, gxy
        grad_x *= m_y
        grad_x -= np.multiply(gyx, m_x, out=gyx)
        grad_x *= sign
        grad_y *= m_y
        grad_y -= np.multiply(gyy, m_x, out=gyy)
        grad_y *= sign
    else:  # ngf: cost 1 - (G . m)^2, gradient -2 (G . m) J_G^T m, G and m edge-normalised
        dot = np.multiply(g_x, m_x, out=g_x)
        dot += np.multiply(g_y, m_y, out=g_y)
        cost = np.multiply(dot, dot, out=g_y)
        np.subtract(np.float32(1.0), cost, out=cost)
        dot *= np.float32(-2.0)
        grad_x, grad_y = gxx, gxy
        grad_x *= m_x
        grad_x += np.multiply(gyx, m_y, out=gyx)
        grad_x *= dot
        grad_y *= m_x
        grad_y += np.multiply(gyy, m_y, out=gyy)
        grad_y *= dot
    free = None
    if config.intensity_weight > 0:
        weight = np.float32(config.intensity_weight)
        residual = extra["R"]
        residual -= nodes.value
        cost += weight * residual * residual
        residual *= 2 * weight
        grad_x += np.multiply(extra["R_x"], residual, out=extra["R_x"])
        grad_y += np.multiply(extra["R_y"], residual, out=extra["R_y"])
    if config.plateau_threshold > 0:
        free = (extra["|grad R|"] < config.plateau_threshold) | (
            nodes.grad_norm < config.plateau_threshold
        )
    norm = grad_x * grad_x
    norm += grad_y * grad_y
    np.sqrt(norm, out=norm)
    tiny = np.float32(1e-12)
    flat = norm <= tiny
    scale = np.divide(np.float32(-1.0), np.maximum(norm, tiny, out=norm), out=norm)
    scale[flat] = 0
    grad_x *= scale
    grad_y *= scale
    direction = cv2.merge([grad_x, grad_y])
    if free is not None:
        direction[free] = 0.0
    return Evaluation(det=det, cost=cost, direction=direction, free=free)
