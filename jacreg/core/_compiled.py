"""The numba kernels of :mod:`jacreg.core.kernels` (see there); importing this imports numba."""

from __future__ import annotations

import math
import os

import numpy as np
from numba import njit, prange

from .kernels import DETERMINANT, NGF, NORMALIZED_DETERMINANT  # noqa: F401 - used by the kernels

# error_model numpy: a float division by zero gives inf/nan, as in numpy, instead of a
# branch and a Python exception per division
_jit = njit(cache=True, parallel=True, fastmath=False, error_model="numpy")
_inline = njit(cache=True, fastmath=False, error_model="numpy", inline="always")

# constants of the numpy path (objectives.py) as float32 scalars: numba keeps float32
# arithmetic in float32 only when no float64 literal takes part
_F0, _F1, _F2, _F4 = np.float32(0.0), np.float32(1.0), np.float32(2.0), np.float32(4.0)
_DET_NOISE = np.float32(4.0 * np.finfo(np.float32).eps)
_NGF_DELTA = np.float32(0.2)  # objectives.NGF_DELTA
_TINY = np.float32(1e-12)


@_inline
def _corners(h, w, x, y):
    """Flat offsets of the four corners at ``(x, y)`` in a ``(h, w, 4)`` field, and weights.

    Bilinear with the border replicated, as ``cv2.remap`` (``INTER_LINEAR``,
    ``BORDER_REPLICATE``) does with float maps on four float32 channels.
    """
    # clamping the position first gives the replicated border's values (both corners of
    # a clamped axis are the border pixel) and keeps NaN or inf positions in bounds
    if not x >= _F0:
        x = _F0
    if not x <= w - 1:
        x = np.float32(w - 1)
    if not y >= _F0:
        y = _F0
    if not y <= h - 1:
        y = np.float32(h - 1)
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = x - fx, y - fy
    x0, y0 = np.int64(fx), np.int64(fy)
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    sx, sy = _F1 - tx, _F1 - ty
    return ((y0 * w + x0) * 4, (y0 * w + x1) * 4, (y1 * w + x0) * 4, (y1 * w + x1) * 4,
            sx * sy, tx * sy, sx * ty, tx * ty)


@_inline
def _channel(flat, c, b00, b01, b10, b11, w00, w01, w10, w11):
    """Channel ``c`` of a flat four-channel field, weighted as :func:`_corners` says."""
    return (w00 * flat[b00 + c] + w01 * flat[b01 + c]
            + w10 * flat[b10 + c] + w11 * flat[b11 + c])


@_inline
def _node(values, derivs, m_x, m_y, m_value, m_norm, h, w, k, x, y, code, weight, plateau):
    """Node ``k``'s ``(direction_x, direction_y, det, cost, free, strength)`` at ``(x, y)``.

    Float32; ``strength`` is the cost gradient's norm ``|grad c_k|`` before the
    normalisation (what ``optimize.step_scale: percentile`` scales the step by).

    The arithmetic of :func:`jacreg.core.objectives.evaluate_rows`; ``values`` and
    ``derivs`` are the flattened ``(h, w, 4)`` reference fields, the node arrays flat.
    """
    b00, b01, b10, b11, w00, w01, w10, w11 = _corners(h, w, x, y)
    g_x = _channel(values, 0, b00, b01, b10, b11, w00, w01, w10, w11)
    g_y = _channel(values, 1, b00, b01, b10, b11, w00, w01, w10, w11)
    mx, my = m_x[k], m_y[k]
    dot = g_x * mx + g_y * my
    det = g_x * my - g_y * mx
    if abs(det) <= np.sqrt(dot * dot + det * det) * _DET_NOISE:
        det = _F0  # rounding noise of parallel gradients (objectives._rounded_to_zero)
    if code == NGF:  # the algebra of objectives.ngf_factors, in its order of operations
        total = (g_x * g_x + g_y * g_y) + (mx * mx + my * my)  # S
        inverse = _F1 / (total + _NGF_DELTA)
        ratio = total * inverse
        twice = dot * inverse
        twice = twice + twice
        cost = (ratio - twice) * (ratio + twice)
        four = inverse * _F4
        alpha, beta = (ratio - cost) * four, twice * four
        factor_a = alpha * g_x - beta * mx
        factor_b = alpha * g_y - beta * my
    else:
        cost = abs(det)
        factor_a, factor_b = my, -mx
        if det < 0:
            factor_a, factor_b = -my, mx
        elif det == 0:
            factor_a, factor_b = _F0, _F0
    # derivatives: (dG_x/dx, dG_x/dy, dG_y/dx, dG_y/dy)
    grad_x = (_channel(derivs, 0, b00, b01, b10, b11, w00, w01, w10, w11) * factor_a
              + _channel(derivs, 2, b00, b01, b10, b11, w00, w01, w10, w11) * factor_b)
    grad_y = (_channel(derivs, 1, b00, b01, b10, b11, w00, w01, w10, w11) * factor_a
              + _channel(derivs, 3, b00, b01, b10, b11, w00, w01, w10, w11) * factor_b)
    scale = _F1
    if weight > 0 or plateau > 0:
        scale = _channel(values, 3, b00, b01, b10, b11, w00, w01, w10, w11)
    if weight > 0:  # + w (R - M)^2, gradient 2 w (R - M) s G
        residual = _channel(values, 2, b00, b01, b10, b11, w00, w01, w10, w11) - m_value[k]
        cost += weight * residual * residual
        pull = _F2 * weight * residual * scale
        grad_x += g_x * pull
        grad_y += g_y * pull
    free = False
    if plateau > 0:
        free = np.sqrt(g_x * g_x + g_y * g_y) * scale < plateau or m_norm[k] < plateau
    norm = np.sqrt(grad_x * grad_x + grad_y * grad_y)
    inverse = _F0
    if norm > _TINY and not free:
        inverse = -_F1 / norm
    return grad_x * inverse, grad_y * inverse, det, cost, free, norm


@_jit
def evaluate_kernel(values, derivs, m_x, m_y, m_value, m_norm, h, w, positions, code, weight,
                    plateau, direction, det, cost, free, strength, with_strength, row_sad,
                    row_cost):
    """The objective at every node's position, in place into the flat output arrays.

    All arrays are flat (node ``k = i w + j``; ``positions`` and ``direction``
    interleave x and y); ``strength`` gets ``|grad c_k|`` when ``with_strength``
    (else it is not touched and may be of any size); ``row_sad`` and ``row_cost``
    (h,) float64 get each row's sum of ``|det|`` and of the cost (the iteration
    record's SAD and total cost, without another pass).
    """
    for i in prange(h):
        sad = 0.0
        total = 0.0
        for k in range(i * w, (i + 1) * w):
            d_x, d_y, d, c, f, g = _node(values, derivs, m_x, m_y, m_value, m_norm, h, w, k,
                                         positions[2 * k], positions[2 * k + 1], code, weight,
                                         plateau)
            direction[2 * k] = d_x
            direction[2 * k + 1] = d_y
            det[k] = d
            cost[k] = c
            free[k] = f
            if with_strength:
                strength[k] = g
            sad += abs(d)
            total += c
        row_sad[i] = sad
        row_cost[i] = total


@_jit
def rk4_kernel(values, derivs, m_x, m_y, m_value, m_norm, h, w, positions, k1, weight_w,
               lengths, uniform, h_step, code, weight, plateau, step):
    """Each node's own step ``w_d h RK4(p)``, as :func:`jacreg.core.optimizer.gradient_step`.

    ``k1`` is the unit direction at ``positions`` (the current evaluation),
    ``weight_w`` the damping weight already divided by 6 (0 on free nodes);
    ``lengths`` the per-node ``h`` unless ``uniform`` (then ``h_step``). The
    three further evaluations of each node are fused into one pass; arrays flat.
    """
    for i in prange(h):
        # stage by stage along the row: the nodes of one stage are independent, so the
        # processor overlaps their latencies (a node's four stages in a row are a chain)
        first = i * w
        b_x, b_y = np.empty(w, np.float32), np.empty(w, np.float32)
        c_x, c_y = np.empty(w, np.float32), np.empty(w, np.float32)
        for j in range(w):
            k = first + j
            half = (h_step if uniform else lengths[k]) / _F2
            b_x[j], b_y[j], _, _, _, _ = _node(
                values, derivs, m_x, m_y, m_value, m_norm, h, w, k,
                positions[2 * k] + k1[2 * k] * half, positions[2 * k + 1] + k1[2 * k + 1] * half,
                code, weight, plateau)
        for j in range(w):
            k = first + j
            half = (h_step if uniform else lengths[k]) / _F2
            c_x[j], c_y[j], _, _, _, _ = _node(
                values, derivs, m_x, m_y, m_value, m_norm, h, w, k,
                positions[2 * k] + b_x[j] * half, positions[2 * k + 1] + b_y[j] * half,
                code, weight, plateau)
        for j in range(w):
            k = first + j
            length = h_step if uniform else lengths[k]
            e_x, e_y, _, _, _, _ = _node(
                values, derivs, m_x, m_y, m_value, m_norm, h, w, k,
                positions[2 * k] + c_x[j] * length, positions[2 * k + 1] + c_y[j] * length,
                code, weight, plateau)
            factor = weight_w[k] * length
            step[2 * k] = ((b_x[j] + c_x[j]) * _F2 + k1[2 * k] + e_x) * factor
            step[2 * k + 1] = ((b_y[j] + c_y[j]) * _F2 + k1[2 * k + 1] + e_y) * factor


@_jit
def neighbour_average_kernel(positions, step, info, classes, boundary, distance_on,
                             info_on, local, out):
    """The weighted 8-neighbour mean of the steps (``NeighbourAverage.term``), in place.

    ``info`` (H, W) is ``w_info`` per node (read at the neighbour), ``classes``
    (H, W) the sign classes and ``boundary`` (H, W) the summed boundary weights,
    read only when ``local``; neighbours outside the mesh or of another class
    count with weight 0.
    """
    h, w = positions.shape[0], positions.shape[1]
    for i in prange(h):
        for j in range(w):
            num_x = 0.0
            num_y = 0.0
            den = 0.0
            for dy in range(-1, 2):
                n_i = i + dy
                if n_i < 0 or n_i >= h:
                    continue
                for dx in range(-1, 2):
                    n_j = j + dx
                    if (dy == 0 and dx == 0) or n_j < 0 or n_j >= w:
                        continue
                    if local and classes[n_i, n_j] != classes[i, j]:
                        continue
                    weight = 0.0
                    if distance_on:
                        # float32 distance, as the numpy path's complex64 abs
                        ex = np.float32(positions[n_i, n_j, 0] - positions[i, j, 0])
                        ey = np.float32(positions[n_i, n_j, 1] - positions[i, j, 1])
                        weight = 1.0 / max(math.sqrt(float(ex) * ex + float(ey) * ey), 1e-3)
                    if info_on:
                        weight += float(info[n_i, n_j])
                    num_x += weight * step[n_i, n_j, 0]
                    num_y += weight * step[n_i, n_j, 1]
                    den += weight
            if local:
                den += float(boundary[i, j])
            if den > 0:
                out[i, j, 0] = num_x / den
                out[i, j, 1] = num_y / den
            else:
                out[i, j, 0] = 0.0
                out[i, j, 1] = 0.0


@_inline
def _cross(ax, ay, bx, by, cx, cy):
    """Twice the signed area of triangle (a, b, c), in float32 as ``triangle_areas``."""
    ux, uy = np.float32(bx - ax), np.float32(by - ay)
    vx, vy = np.float32(cx - ax), np.float32(cy - ay)
    return np.float32(ux * vy - uy * vx)


@_jit
def fold_check_kernel(positions, velocity, ok_upper, ok_lower, flip_upper, flip_lower):
    """The fold guard's first whole-mesh check, per cell, in place.

    ``ok_*`` (H-1, W-1) get whether each triangle is positive before the step,
    ``flip_*`` whether it was and is not after ``positions + velocity``.
    Returns nothing; the caller derives the offending nodes.
    """
    h, w = positions.shape[0], positions.shape[1]
    for i in prange(h - 1):
        for j in range(w - 1):
            ax, ay = positions[i, j, 0], positions[i, j, 1]
            bx, by = positions[i, j + 1, 0], positions[i, j + 1, 1]
            cx, cy = positions[i + 1, j + 1, 0], positions[i + 1, j + 1, 1]
            ex, ey = positions[i + 1, j, 0], positions[i + 1, j, 1]
            up = _cross(ax, ay, bx, by, cx, cy) > 0
            low = _cross(ax, ay, cx, cy, ex, ey) > 0
            ax2 = np.float32(ax + velocity[i, j, 0])
            ay2 = np.float32(ay + velocity[i, j, 1])
            bx2 = np.float32(bx + velocity[i, j + 1, 0])
            by2 = np.float32(by + velocity[i, j + 1, 1])
            cx2 = np.float32(cx + velocity[i + 1, j + 1, 0])
            cy2 = np.float32(cy + velocity[i + 1, j + 1, 1])
            ex2 = np.float32(ex + velocity[i + 1, j, 0])
            ey2 = np.float32(ey + velocity[i + 1, j, 1])
            ok_upper[i, j] = up
            ok_lower[i, j] = low
            flip_upper[i, j] = up and _cross(ax2, ay2, bx2, by2, cx2, cy2) <= 0
            flip_lower[i, j] = low and _cross(ax2, ay2, cx2, cy2, ex2, ey2) <= 0


def cold(name: str) -> bool:
    """Whether kernel ``name`` has no up-to-date entry in numba's disk cache (its call compiles).

    Read from the cache's index file (numba's own layout; False where it cannot be
    read): missing, or older than this source file. Per kernel, since a run compiles
    only the kernels it uses.
    """
    try:
        path = globals()[name]._cache._cache_file._index_path
        return not os.path.exists(path) or os.path.getmtime(path) < os.path.getmtime(__file__)
    except (AttributeError, KeyError, OSError):
        return False
