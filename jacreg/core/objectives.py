"""The per-node objectives and their evaluation at the nodes (METHOD sections 2 and 9).

For node ``k`` at position ``p`` the thesis's cost is ``|d_k(p)|`` with the
determinant of the gradient pair

    d_k(p) = R_x(p) * gM_k,y - R_y(p) * gM_k,x

where ``∇R(p)`` is bilinearly interpolated and ``gM_k = ∇M(x_k)`` is read once
per cycle at the node's original pixel. The same machinery evaluates the two
alternatives of METHOD section 9: the determinant of edge-normalised gradients
and a normalised-gradient-field cost (``1 - cos^2``, see :func:`ngf_factors`).
Each objective is a class behind the small interface of :class:`Objective`,
chosen by its config name from :data:`OBJECTIVES`; adding one is a class and a
registry entry.

The derivatives of the reference's gradient field are central differences of
it, whatever the image gradient (:func:`jacreg.core.sampling.image_gradient`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from . import kernels
from .masks import node_weights, restrict_reference
from .sampling import as_vectors, edge_normalize, image_gradient, row_bands, sample
from .settings import StepSettings
from .similarity import LazyState, similarity_of


def determinant_map(
    ref_grad: tuple[np.ndarray, np.ndarray], mat_grad: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Determinant of the gradient pair ``d(x) = R_x M_y - R_y M_x`` on the pixel grid."""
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
    - ``derivatives``: ``(dG_x/dx, dG_x/dy, dG_y/dx, dG_y/dy)``, i.e. the gradients
      of ``G_x`` and ``G_y`` as complex numbers ``grad G_x``, ``grad G_y``.
    """

    values: np.ndarray  # (H, W, 4) float32
    derivatives: np.ndarray  # (H, W, 4) float32
    masked: bool = False  # restricted to a reference mask: s = 0 outside it (core.masks)


@dataclass(frozen=True)
class NodeFeatures:
    """Matching-side data of every node, read at its original pixel."""

    m_x: np.ndarray  # objective's matching gradient, x component (H, W) float32
    m_y: np.ndarray
    value: np.ndarray  # preprocessed matching intensity M(x_k)
    grad_norm: np.ndarray  # |∇M(x_k)| of the raw gradient (information weight)
    information_scale: float = 1.0  # factor on |gM| / |d| (downsampled levels: jacreg.core.pyramid)
    similarity: LazyState | None = None  # optimize.similarity other than ssd (core.similarity)
    passive: np.ndarray | None = None  # bool (H, W): outside the matching mask, no own step

    @cached_property
    def m_conj(self) -> np.ndarray:
        """``m_x - i m_y`` as complex64: ``G conj(m) = (G . m) - i d`` in one multiplication."""
        m_conj = np.empty(self.m_x.shape, dtype=np.complex64)
        m_conj.real, m_conj.imag = self.m_x, -self.m_y
        return m_conj

    @cached_property
    def m_square(self) -> np.ndarray:
        """``|m|^2`` (float32, summed as :func:`ngf_factors` sums ``|G|^2``): fixed per cycle."""
        m_square = self.m_x * self.m_x
        m_square += self.m_y * self.m_y
        return m_square


@dataclass
class Evaluation:
    """The objective at the nodes' current positions."""

    det: np.ndarray | None  # signed determinant d_k(p_k) (None for a direction-only call)
    cost: np.ndarray | None  # per-node cost (|d| for the determinant objectives)
    direction: np.ndarray  # (H, W, 2) unit descent direction, 0 where undefined
    free: np.ndarray | None  # bool (H, W): nodes exempt from own motion (plateaus), or None
    sad: float | None = None  # sum |det| when the kernel computed it (jacreg.core.kernels)
    total_cost: float | None = None  # sum of the cost, likewise
    # |grad_p c| per node (H, W), kept for optimize.step_scale: percentile (numpy path only)
    strength: np.ndarray | None = None


def objective_of(settings: StepSettings) -> Objective:
    """The :class:`Objective` that ``settings.objective`` names (see :data:`OBJECTIVES`)."""
    try:
        return OBJECTIVES[settings.objective]
    except KeyError:
        raise ValueError(f"unknown objective {settings.objective!r}; one of "
                         f"{', '.join(OBJECTIVES)}") from None


def objective_gradient(
    image: np.ndarray, config: StepSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(I_x, I_y, G_x, G_y)``: the raw gradient and the one the objective uses.

    ``G`` is the raw gradient for the thesis's determinant, the edge-normalised
    one for the normalised determinant and the NGF cost (:meth:`Objective.gradient`).
    """
    raw_x, raw_y = image_gradient(image, config.gradient)
    return (raw_x, raw_y, *objective_of(config).gradient(raw_x, raw_y, config))


def reference_fields(reference: np.ndarray, config: StepSettings,
                     inside: np.ndarray | None = None) -> ReferenceFields:
    """Precompute the reference fields the objective samples at sub-pixel positions.

    The float32 stacks are filled one channel at a time, so no float64 copy of
    a whole stack is ever held. ``inside`` (bool (H, W), the reference mask)
    zeroes the gradient channels outside it, so that positions there exert no
    force (:func:`jacreg.core.masks.restrict_reference`).
    """
    ref_x, ref_y, g_x, g_y = objective_gradient(reference, config)
    values = np.empty((*reference.shape, 4), dtype=np.float32)
    values[..., 0], values[..., 1], values[..., 2] = g_x, g_y, reference
    values[..., 3] = objective_of(config).gradient_scale(ref_x, ref_y, config)
    derivatives = np.empty_like(values)
    derivatives[..., 1], derivatives[..., 0] = np.gradient(g_x)  # d/dy, d/dx
    derivatives[..., 3], derivatives[..., 2] = np.gradient(g_y)
    restrict_reference(values, derivatives, inside)
    return ReferenceFields(values, derivatives, masked=inside is not None)


#: ``w_info = |gM| / |d|`` in 8-bit units relative to the [0, 1] scale: ``|gM|`` grows
#: by 255 and the determinant by ``255^2``, so the weight shrinks by 255.
EIGHT_BIT_INFORMATION = 1.0 / 255.0


def node_features(matching: np.ndarray, config: StepSettings,
                  information_scale: float = 1.0,
                  inside: np.ndarray | None = None) -> NodeFeatures:
    """Read every node's matching gradient (and intensity) at its original pixel.

    ``information_scale`` is the level's factor on ``w_info`` (:mod:`jacreg.core.pyramid`);
    with ``regularization.information_unit: 8-bit`` (the thesis preset) it is
    multiplied by :data:`EIGHT_BIT_INFORMATION`, so ``w_info`` is the thesis's.
    ``inside`` (bool (H, W), the matching mask) makes the nodes outside it
    passive: no own step, information weight 0 (``grad_norm`` 0), left out of
    the similarity terms' statistics (:mod:`jacreg.core.masks`).
    """
    if config.regularization.information_unit == "8-bit":
        information_scale = information_scale * EIGHT_BIT_INFORMATION
    mat_x, mat_y, m_x, m_y = objective_gradient(matching, config)
    grad_norm = np.hypot(mat_x, mat_y).astype(np.float32)
    passive = None if inside is None else ~inside
    if passive is not None:
        grad_norm[passive] = 0.0
    return NodeFeatures(
        m_x=m_x.astype(np.float32),
        m_y=m_y.astype(np.float32),
        value=np.asarray(matching, dtype=np.float32),
        grad_norm=grad_norm,
        information_scale=information_scale,
        similarity=_similarity_state(matching, config, inside),
        passive=passive,
    )


def _similarity_state(matching: np.ndarray, config: StepSettings,
                      inside: np.ndarray | None = None) -> LazyState | None:
    """The cycle's state of ``optimize.similarity`` (None for the inline SSD term or no weight)."""
    similarity = similarity_of(config)
    if similarity is None or config.intensity_weight <= 0:
        return None
    return LazyState(similarity, np.asarray(matching, dtype=np.float32), config,
                     weights=node_weights(inside))


def evaluate(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    config: StepSettings,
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
    if compiled_applies(nodes, config, shape[0] * shape[1]):
        return _evaluate_compiled(fields, nodes, positions, config, direction_only)
    direction = np.empty((*shape, 2), dtype=np.float32)
    det = cost = free = strength = None
    if nodes.similarity is not None:  # global / windowed statistics: once per evaluation
        sampled = sample(fields.values, positions)
        # with a reference mask, only the nodes whose position reads some inside (s > 0) count
        nodes.similarity.update(fields.values[..., 2], sampled[..., 2],
                                sampled[..., 3] > 0 if fields.masked else None)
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
        if part.strength is not None:
            strength = np.empty(shape, np.float32) if strength is None else strength
            strength[rows] = part.strength
    return Evaluation(det=det, cost=cost, direction=direction, free=free, strength=strength)


def compiled_applies(nodes: NodeFeatures, config: StepSettings, count: int) -> bool:
    """Whether the compiled kernels evaluate these ``count`` nodes.

    Only for the built-in objectives, and only with the SSD intensity term: the kernels
    fuse that term inline and know nothing of the ``ncc``/``mi`` states, which would
    otherwise be silently replaced by SSD; and only for the analytic cost gradient.
    """
    return (nodes.similarity is None and kernels.objective_code(objective_of(config)) >= 0
            and config.cost_gradient == "analytic" and kernels.available(count))


def kernel_arguments(fields: ReferenceFields, nodes: NodeFeatures, config: StepSettings
                     ) -> tuple:
    """The leading arguments of the compiled evaluations (:mod:`jacreg.core.kernels`).

    The fields and node arrays flattened (views), then the mesh's ``(H, W)``.
    """
    def flat(array: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(array, dtype=np.float32).reshape(-1)

    return (flat(fields.values), flat(fields.derivatives), flat(nodes.m_x), flat(nodes.m_y),
            flat(nodes.value), flat(nodes.grad_norm), *fields.values.shape[:2])


def kernel_settings(config: StepSettings) -> tuple[int, np.float32, np.float32]:
    """``(objective code, intensity weight, plateau threshold)`` of the compiled evaluations."""
    return (kernels.objective_code(objective_of(config)), np.float32(config.intensity_weight),
            np.float32(config.plateau_threshold))


def _evaluate_compiled(fields: ReferenceFields, nodes: NodeFeatures, positions: np.ndarray,
                       config: StepSettings, direction_only: bool) -> Evaluation:
    """:func:`evaluate` in one fused pass (:func:`jacreg.core.kernels.evaluate_kernel`)."""
    shape = positions.shape[:2]
    direction = np.empty((*shape, 2), np.float32)
    det, cost = np.empty(shape, np.float32), np.empty(shape, np.float32)
    free = np.empty(shape, bool)
    row_sad, row_cost = np.empty(shape[0]), np.empty(shape[0])
    # the first stage's |grad c| scales the step (optimize.step_scale), as on the numpy path
    with_strength = config.step_scale != "unit" and not direction_only
    strength = np.empty(shape if with_strength else (1,), np.float32)
    kernels.evaluate_kernel(*kernel_arguments(fields, nodes, config), positions.reshape(-1),
                            *kernel_settings(config), direction.reshape(-1), det.reshape(-1),
                            cost.reshape(-1), free.reshape(-1), strength.reshape(-1),
                            with_strength, row_sad, row_cost)
    signed = objective_of(config).signed
    return Evaluation(
        det=None if direction_only and not signed else det,
        cost=None if direction_only else cost,
        direction=direction,
        free=free if config.plateau_threshold > 0 else None,
        strength=strength if with_strength else None,
        sad=float(row_sad.sum()), total_cost=float(row_cost.sum()))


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


def ngf_factors(gradient: np.ndarray, m_x: np.ndarray, m_y: np.ndarray,
                m_square: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NGF cost ``c`` and the factors ``a, b`` of its gradient ``a grad G_x + b grad G_y``.

    With ``G`` the edge-normalised gradient of the reference at ``p`` (complex)
    and ``m`` the node's, ``S = |G|^2 + |m|^2``, ``d = G . m`` and the edge
    constant ``delta``

        c = (S^2 - 4 d^2) / (S + delta)^2 = |G - m|^2 |G + m|^2 / (S + delta)^2

    which is ``1 - cos^2`` of the angle for strong gradients of equal length,
    0 for ``G = ±m`` (so sign-invariant), and high (``|m|^4 / (|m|^2 + delta)^2``)
    for an edge of either image on a plateau of the other. Unlike ``1 - (G . m)^2``
    its minimum over ``p`` is at ``G = ±m`` exactly, so a node whose reference
    gradient equals its own (identical images) does not move, where
    ``1 - (G . m)^2`` pulls it toward stronger edges. Its gradient in ``G`` is

        grad_G c = alpha G - beta m,  alpha = 4 (S / (S + delta) - c) / (S + delta),
                                      beta = 8 d / (S + delta)^2

    (about 20 passes over the nodes where the ``|G - m|, |G + m|`` form took 32).
    ``m_square`` is ``|m|^2`` if the caller has it (it is fixed per cycle).
    """
    g_x, g_y = gradient.real, gradient.imag
    # d and S summed in the same order as |m|^2, so that for G = ±m exactly (identical
    # images at the identity) S = ±2 d bitwise and the cost and its gradient are exactly 0
    # (numpy's complex product G conj(m) rounds its real part differently: not reused here)
    dot = g_x * m_x
    dot += g_y * m_y
    if m_square is None:
        m_square = m_x * m_x
        m_square += m_y * m_y
    total = g_x * g_x
    total += g_y * g_y
    total += m_square
    inverse = np.add(total, NGF_DELTA)
    np.divide(np.float32(1.0), inverse, out=inverse)  # t = 1 / (S + delta)
    ratio = np.multiply(total, inverse, out=total)  # S t
    twice = np.multiply(dot, inverse, out=dot)
    twice += twice  # 2 d t
    cost = ratio - twice  # c = (S t - 2 d t)(S t + 2 d t), exactly 0 at G = ±m
    cost *= ratio + twice
    inverse *= np.float32(4.0)  # 4 t
    alpha = np.subtract(ratio, cost, out=ratio)
    alpha *= inverse
    beta = np.multiply(twice, inverse, out=twice)  # 8 d t^2
    factor_a = alpha * g_x
    factor_a -= beta * m_x
    factor_b = np.multiply(alpha, g_y, out=alpha)
    factor_b -= beta * m_y
    return cost, factor_a, factor_b


def evaluate_rows(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    rows: slice,
    positions: np.ndarray,
    config: StepSettings,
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
    values = sample(fields.values, positions, config.outside)  # (h, W, 4): G_x, G_y, R, s
    # optimize.cost_gradient: difference takes the slope from the sampled cost alone (the
    # SSD term included): the derivative fields and the analytic gradient are not needed
    difference = config.cost_gradient == "difference" and nodes.similarity is None
    gradient = values.view(np.complex64)[..., 0]  # G = G_x + i G_y
    m_x, m_y = nodes.m_x[rows], nodes.m_y[rows]
    objective = objective_of(config)
    det = None
    if objective.signed or not direction_only:  # (3 of RK4's 4 NGF evaluations skip this)
        # G conj(m) = (G . m) + i (G_y m_x - G_x m_y) = dot - i det
        product = gradient * nodes.m_conj[rows]
        det = _rounded_to_zero(np.negative(product.imag), product)
    # the cost gradient is a grad G_x + b grad G_y (+ the intensity term): per-node real
    # factors a, b, so that each complex vector is touched once
    known = {"m_square": nodes.m_square[rows]} if objective.takes_m_square else {}
    cost, factor_a, factor_b = objective.cost_factors(gradient, m_x, m_y, det, direction_only,
                                                      **known)
    grad = None
    if not difference:
        # (h, W, 2) complex: grad G_x, grad G_y
        derivs = sample(fields.derivatives, positions, config.outside).view(np.complex64)
        grad = derivs[..., 0] * factor_a
        grad += derivs[..., 1] * factor_b
    free = None
    scale = values[..., 3]
    if nodes.similarity is not None:  # + w s_k(p), gradient w ds/dW s G (core.similarity)
        weight = np.float32(config.intensity_weight)
        term_cost, slope = nodes.similarity.term(rows, values[..., 2], direction_only)
        if not direction_only:
            cost += weight * term_cost
        slope *= weight
        slope *= scale
        grad += gradient * slope
    elif config.intensity_weight > 0:  # + w (R - M)^2, gradient 2 w (R - M) s G
        weight = np.float32(config.intensity_weight)
        residual = np.subtract(values[..., 2], nodes.value[rows])
        if not direction_only:
            cost += weight * residual * residual
        if grad is not None:
            residual *= 2 * weight
            residual *= scale
            grad += gradient * residual
    if config.plateau_threshold > 0:
        raw_norm = np.abs(gradient)
        raw_norm *= scale
        free = ((raw_norm < config.plateau_threshold)
                | (nodes.grad_norm[rows] < config.plateau_threshold))
    if difference:
        grad = _difference_gradient(fields, nodes, rows, positions, config)
    # unit direction -grad / |grad|, zero where |grad| is ~0
    norm = np.abs(grad)
    tiny = np.float32(1e-12)
    inverse = np.divide(np.float32(-1.0), norm, out=np.zeros_like(norm), where=norm > tiny)
    if free is not None:
        inverse[free] = 0.0
    direction = np.multiply(grad, inverse, out=grad)
    # the first stage's |grad c| scales the step (optimize.step_scale); RK4's later stages
    # (direction_only) need only their directions
    strength = norm if config.step_scale != "unit" and not direction_only else None
    return Evaluation(det=det, cost=cost, direction=direction, free=free, strength=strength)


#: Half the spacing (px) of :func:`_difference_gradient`'s central differences.
DIFFERENCE_HALF_STEP = np.float32(0.5)


def _sampled_cost(fields: ReferenceFields, nodes: NodeFeatures, rows: slice,
                  positions: np.ndarray, config: StepSettings
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Each node's cost at ``positions`` (objective + the inline SSD term), nothing else.

    Also whether each position reads the reference (``s > 0``): outside a reference
    mask (:func:`jacreg.core.masks.restrict_reference`) and, with ``outside: zero``,
    beyond the image, every channel but the kept intensity reads 0.
    """
    values = sample(fields.values, positions, config.outside)
    gradient = values.view(np.complex64)[..., 0]
    objective = objective_of(config)
    product = gradient * nodes.m_conj[rows]
    det = _rounded_to_zero(np.negative(product.imag), product)
    known = {"m_square": nodes.m_square[rows]} if objective.takes_m_square else {}
    cost = objective.cost_factors(gradient, nodes.m_x[rows], nodes.m_y[rows], det, False,
                                  **known)[0]
    if config.intensity_weight > 0:
        residual = np.subtract(values[..., 2], nodes.value[rows])
        cost += np.float32(config.intensity_weight) * residual * residual
    return cost, values[..., 3] > 0


def _difference_gradient(fields: ReferenceFields, nodes: NodeFeatures, rows: slice,
                         positions: np.ndarray, config: StepSettings) -> np.ndarray:
    """``grad_p c`` (complex) by central differences of the sampled cost at +-0.5 px.

    ``optimize.cost_gradient: difference``: the cost's slope over one pixel rather
    than its derivative at the point, which on noisy or aliased pairs is smoother
    (issue 14's dense sketch). Four more samplings of the reference per evaluation;
    with ``similarity: ncc | mi`` (whose terms need their states' gradients) the
    analytic gradient stays. The spacing is in pixels of the cycle's mesh (``f`` image
    pixels on a level downsampled by ``f``). A slope is 0 wherever either sample reads
    no reference (``s = 0``: outside a reference mask, or beyond the image with
    ``outside: zero``), as the analytic gradient is there: the cost's jump at such an
    edge is no force.
    """
    offsets = ((DIFFERENCE_HALF_STEP, 0.0), (0.0, DIFFERENCE_HALF_STEP))
    slopes = []
    for dx, dy in offsets:
        shift = np.array([dx, dy], np.float32)
        ahead, ahead_reads = _sampled_cost(fields, nodes, rows, positions + shift, config)
        behind, behind_reads = _sampled_cost(fields, nodes, rows, positions - shift, config)
        slope = np.subtract(ahead, behind, out=ahead)  # / (2 * 0.5 px)
        slope[~(ahead_reads & behind_reads)] = 0.0
        slopes.append(slope)
    return (slopes[0] + np.complex64(1j) * slopes[1]).astype(np.complex64)


# ---------------------------------------------------------------------------
# the objectives


class Objective:
    """A per-node cost ``c_k(p)``: what the evaluation, the cycle and the pyramid ask of it.

    An objective sees the reference gradient ``G`` at the node's position (complex,
    ``G_x + i G_y``) and the node's own matching gradient ``m``; it chooses which
    gradient ``G`` is (:meth:`gradient`) and returns its cost with the factors
    ``a, b`` of the cost's gradient ``a grad G_x + b grad G_y`` (:meth:`cost_factors`).
    The intensity term ``w (R(p) - M_k)^2`` is added by the evaluation, whatever
    the objective.

    Attributes
    ----------
    signed : bool
        The cost is ``|d|`` of the signed determinant ``d`` (which the cost's
        gradient needs even when only the direction is asked for).
    takes_m_square : bool
        :meth:`cost_factors` takes the keyword ``m_square`` (the nodes' ``|m|^2``).
    unit_power : int
        The cost is in (intensity per pixel) ** ``unit_power``: 2 for the raw
        determinant, 0 for the edge-normalised objectives (no unit). A level
        downsampled by ``f`` converts the cost's thresholds and weights by
        ``f ** unit_power`` (:meth:`at_level`).
    """

    signed = False
    unit_power = 0
    takes_m_square = False

    def gradient(self, raw_x: np.ndarray, raw_y: np.ndarray, config: StepSettings
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The gradient ``G`` the cost uses, from the raw image gradient (edge-normalised)."""
        return edge_normalize(raw_x, raw_y, config.edge_eps)

    def gradient_scale(self, raw_x: np.ndarray, raw_y: np.ndarray, config: StepSettings
                       ) -> np.ndarray | float:
        """The scale ``s`` with ``grad R = s G`` (for the intensity term and the plateaus)."""
        return np.sqrt(raw_x * raw_x + raw_y * raw_y + config.edge_eps ** 2)

    def cost_factors(self, gradient: np.ndarray, m_x: np.ndarray, m_y: np.ndarray,
                     det: np.ndarray | None, direction_only: bool,
                     m_square: np.ndarray | None = None
                     ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """Per-node cost (None when ``direction_only``) and the factors ``a, b`` of its gradient.

        ``gradient`` is ``G`` at the nodes' positions (complex), ``m_x, m_y`` the
        nodes' own gradients, ``det`` the signed determinant (None only when
        ``direction_only`` and the objective is not :attr:`signed`). An objective
        with :attr:`takes_m_square` also gets ``m_square=|m|^2`` (fixed per cycle,
        :attr:`NodeFeatures.m_square`); others are called without it.
        """
        raise NotImplementedError

    def at_level(self, config: StepSettings, factor: int) -> StepSettings:
        """The step settings converted to the pixels of a level downsampled by ``factor``.

        Lengths shrink by ``f`` (step, smoothing sigmas); gradients, measured per
        pixel, grow by ``f`` (edge eps, plateau threshold). The cost's damping,
        near-zero threshold and the weight of the intensity term beside it grow
        by ``f ** unit_power``. (The conversions use the nominal ``f``; when a
        side does not divide by ``f`` the grid's true ratio differs by less than
        ``f / side``.)
        """
        if factor == 1:
            return config
        config = StepSettings.coerce(config)
        reg = config.regularization
        changes = {
            "step": config.step / factor,
            "edge_eps": config.edge_eps * factor,
            "plateau_threshold": config.plateau_threshold * factor,
            "ncc_radius": max(1, round(config.ncc_radius / factor)),
            "regularization": replace(reg, fluid_sigma=reg.fluid_sigma / factor,
                                      elastic_sigma=reg.elastic_sigma / factor),
        }
        if self.unit_power:
            unit = factor ** self.unit_power
            changes.update(damping=config.damping * unit, near_zero=config.near_zero * unit,
                           intensity_weight=config.intensity_weight * unit)
        return replace(config, **changes)

    def information_scale(self, factor: int) -> float:
        """Factor that keeps the information weight ``|gM| / |d|`` in step with the distance weight.

        Both must scale as ``1 / length`` (``f`` at a level of factor ``f``).
        ``|gM|`` grows by ``f`` and the cost by ``f ** unit_power``.
        """
        return float(factor ** self.unit_power)


class NormalizedDeterminant(Objective):
    """``|d|`` of the edge-normalised gradients: the determinant without intensity units."""

    signed = True

    def cost_factors(self, gradient, m_x, m_y, det, direction_only):
        # grad |d| = sign(d) (m_y grad G_x - m_x grad G_y)
        sign = np.sign(det)
        cost = None if direction_only else np.abs(det)
        factor_a, factor_b = sign * m_y, sign * m_x
        np.negative(factor_b, out=factor_b)
        return cost, factor_a, factor_b


class Determinant(NormalizedDeterminant):
    """The thesis's ``|d|`` of the raw gradients (units: intensity^2 per px^2)."""

    unit_power = 2

    def gradient(self, raw_x, raw_y, config):
        return raw_x, raw_y

    def gradient_scale(self, raw_x, raw_y, config):
        return 1.0


class NormalizedGradientField(Objective):
    """The NGF cost ``1 - cos^2`` with a sign-invariant minimum (see :func:`ngf_factors`)."""

    takes_m_square = True

    def cost_factors(self, gradient, m_x, m_y, det, direction_only, m_square=None):
        cost, factor_a, factor_b = ngf_factors(gradient, m_x, m_y, m_square)
        return (None if direction_only else cost), factor_a, factor_b


def relative_eps(raw_x: np.ndarray, raw_y: np.ndarray, fraction: float) -> float:
    """``fraction`` times the image's mean gradient norm: an edge eps that scales with contrast."""
    mean_norm = float(np.mean(np.sqrt(raw_x * raw_x + raw_y * raw_y), dtype=np.float64))
    return fraction * max(mean_norm, 1e-12)  # a constant image: no edges, any eps > 0


class ContrastInvariantGradientField(NormalizedGradientField):
    """NGF with each image's eps relative to its own mean gradient norm (``ngf-relative``).

    ``optimize.edge_eps`` is then a fraction (issue 14's sketch: 0.2), and the
    edge-normalised gradient of ``a M + b`` is ``sign(a)`` times that of ``M``;
    the NGF cost being sign-invariant, the cost of ``(R, a M + b)`` is that of
    ``(R, M)`` for every ``a != 0``: two contrasts of one scene cost the same.
    The relative eps needs no conversion at downsampled levels (it follows the
    level's own gradients).
    """

    def gradient(self, raw_x, raw_y, config):
        return edge_normalize(raw_x, raw_y, relative_eps(raw_x, raw_y, config.edge_eps))

    def gradient_scale(self, raw_x, raw_y, config):
        eps = relative_eps(raw_x, raw_y, config.edge_eps)
        return np.sqrt(raw_x * raw_x + raw_y * raw_y + eps ** 2)

    def at_level(self, config, factor):
        converted = super().at_level(config, factor)
        return converted if factor == 1 else replace(converted, edge_eps=config.edge_eps)


#: The objectives by their config name (``optimize.objective``).
OBJECTIVES: dict[str, Objective] = {
    "determinant": Determinant(),
    "normalized-determinant": NormalizedDeterminant(),
    "ngf": NormalizedGradientField(),
    "ngf-relative": ContrastInvariantGradientField(),
}

#: Objectives that are a (signed) determinant; their nullset decomposes the image.
DETERMINANT_OBJECTIVES = tuple(name for name, item in OBJECTIVES.items() if item.signed)
