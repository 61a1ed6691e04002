"""Real spherical harmonics of the 3DGS renderer, degrees 0–3, and the view-dependent colour kernel.

Basis and band order are those of the reference 3DGS code (Kerbl et al. 2023, ``forward.cu``
``computeColorFromSH``): index 0 is the DC term, band 1 is ordered (−y, +z, −x), bands 2 and 3 follow the
same real-SH convention. Coefficients are raw: colour = max(Σ_k c_k Y_k(dir) + 0.5, 0).

The colour kernel has a hand-written adjoint, ``evaluate_sh_colors_backward_kernel`` (gradients flow to the
coefficients and, through the view direction, to the splat centres): each thread owns its splat's row of
coefficients, so it accumulates their gradients with plain loads and stores instead of the atomics of Warp's
generated adjoint.
"""

import warp as wp

SH_C0 = wp.constant(0.28209479177387814)
SH_C1 = wp.constant(0.4886025119029199)
SH_C2_0 = wp.constant(1.0925484305920792)
SH_C2_1 = wp.constant(-1.0925484305920792)
SH_C2_2 = wp.constant(0.31539156525252005)
SH_C2_3 = wp.constant(-1.0925484305920792)
SH_C2_4 = wp.constant(0.5462742152960396)
SH_C3_0 = wp.constant(-0.5900435899266435)
SH_C3_1 = wp.constant(2.890611442640554)
SH_C3_2 = wp.constant(-0.4570457994644658)
SH_C3_3 = wp.constant(0.3731763325901154)
SH_C3_4 = wp.constant(-0.4570457994644658)
SH_C3_5 = wp.constant(1.445305721320277)
SH_C3_6 = wp.constant(-0.5900435899266435)


vec5 = wp.types.vector(length=5, dtype=float)
vec7 = wp.types.vector(length=7, dtype=float)


@wp.func
def sh_band1(d: wp.vec3) -> wp.vec3:
    """Band-1 basis values (Y_1, Y_2, Y_3) of the 3DGS real SH at unit direction d."""
    return wp.vec3(-SH_C1 * d[1], SH_C1 * d[2], -SH_C1 * d[0])


@wp.func
def sh_band2(d: wp.vec3) -> vec5:
    """Band-2 basis values (Y_4 … Y_8) at unit direction d."""
    x = d[0]
    y = d[1]
    z = d[2]
    return vec5(
        SH_C2_0 * x * y,
        SH_C2_1 * y * z,
        SH_C2_2 * (2.0 * z * z - x * x - y * y),
        SH_C2_3 * x * z,
        SH_C2_4 * (x * x - y * y),
    )


@wp.func
def sh_band3(d: wp.vec3) -> vec7:
    """Band-3 basis values (Y_9 … Y_15) at unit direction d."""
    x = d[0]
    y = d[1]
    z = d[2]
    xx = x * x
    yy = y * y
    zz = z * z
    return vec7(
        SH_C3_0 * y * (3.0 * xx - yy),
        SH_C3_1 * x * y * z,
        SH_C3_2 * y * (4.0 * zz - xx - yy),
        SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        SH_C3_4 * x * (4.0 * zz - xx - yy),
        SH_C3_5 * z * (xx - yy),
        SH_C3_6 * x * (xx - 3.0 * yy),
    )


@wp.func
def sh_band1_gradient(d: wp.vec3, w: wp.vec3) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 1 (k = 1 … 3), the gradient with respect to d of the weighted basis."""
    return wp.vec3(-SH_C1 * w[2], -SH_C1 * w[0], SH_C1 * w[1])


@wp.func
def sh_band2_gradient(d: wp.vec3, w: vec5) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 2 (k = 4 … 8)."""
    x = d[0]
    y = d[1]
    z = d[2]
    return (
        w[0] * SH_C2_0 * wp.vec3(y, x, 0.0)
        + w[1] * SH_C2_1 * wp.vec3(0.0, z, y)
        + w[2] * SH_C2_2 * wp.vec3(-2.0 * x, -2.0 * y, 4.0 * z)
        + w[3] * SH_C2_3 * wp.vec3(z, 0.0, x)
        + w[4] * SH_C2_4 * wp.vec3(2.0 * x, -2.0 * y, 0.0)
    )


@wp.func
def sh_band3_gradient(d: wp.vec3, w: vec7) -> wp.vec3:
    """Σ_k w_k ∇Y_k(d) over band 3 (k = 9 … 15)."""
    x = d[0]
    y = d[1]
    z = d[2]
    xx = x * x
    yy = y * y
    zz = z * z
    return (
        w[0] * SH_C3_0 * wp.vec3(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0)
        + w[1] * SH_C3_1 * wp.vec3(y * z, x * z, x * y)
        + w[2] * SH_C3_2 * wp.vec3(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z)
        + w[3] * SH_C3_3 * wp.vec3(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy)
        + w[4] * SH_C3_4 * wp.vec3(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z)
        + w[5] * SH_C3_5 * wp.vec3(2.0 * x * z, -2.0 * y * z, xx - yy)
        + w[6] * SH_C3_6 * wp.vec3(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0)
    )


@wp.func
def view_direction(mean: wp.vec3, camera_position: wp.vec3) -> wp.vec3:
    """normalise(mean − camera_position); +z for a splat exactly at the camera centre."""
    offset = mean - camera_position
    distance = wp.length(offset)
    if distance > 1.0e-20:
        return offset / distance
    return wp.vec3(0.0, 0.0, 1.0)


@wp.func
def add_to_coefficient(adj_coeffs: wp.array2d(dtype=wp.vec3), i: int, k: int, value: wp.vec3):
    """adj_coeffs[i, k] += value, non-atomically (the calling thread owns row i); nothing for an empty array."""
    if adj_coeffs.shape[0] > 0:
        adj_coeffs[i, k] = adj_coeffs[i, k] + value


@wp.func
def sh_radiance(coeffs: wp.array2d(dtype=wp.vec3), i: int, degree: int, d: wp.vec3) -> wp.vec3:
    """Σ_k c_k Y_k(d) for splat ``i`` (without the +0.5 offset and clamp).

    Args:
        coeffs: Raw SH coefficients, shape [N, K], vec3 (RGB), K >= (degree + 1)².
        i: Splat index.
        degree: SH degree in 0..3.
        d: Unit view direction (splat centre minus camera centre, normalised), world space.
    """
    result = SH_C0 * coeffs[i, 0]
    if degree > 0:
        band1 = sh_band1(d)
        for k in range(3):
            result = result + band1[k] * coeffs[i, 1 + k]
        if degree > 1:
            band2 = sh_band2(d)
            for k in range(5):
                result = result + band2[k] * coeffs[i, 4 + k]
            if degree > 2:
                band3 = sh_band3(d)
                for k in range(7):
                    result = result + band3[k] * coeffs[i, 9 + k]
    return result


@wp.kernel(enable_backward=False)
def evaluate_sh_colors_kernel(
    means: wp.array(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    degree: int,
    camera_position: wp.vec3,
    colors: wp.array(dtype=wp.vec3),
):
    """colors[i] = max(Σ_k c_k Y_k(normalise(means[i] − camera_position)) + 0.5, 0), shape [N], vec3.

    A splat exactly at the camera centre uses the direction +z (its colour is never seen: it is culled).
    """
    i = wp.tid()
    direction = view_direction(means[i], camera_position)
    rgb = sh_radiance(coeffs, i, degree, direction) + wp.vec3(0.5, 0.5, 0.5)
    colors[i] = wp.vec3(wp.max(rgb[0], 0.0), wp.max(rgb[1], 0.0), wp.max(rgb[2], 0.0))


@wp.kernel(enable_backward=False)
def evaluate_sh_colors_backward_kernel(
    means: wp.array(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    degree: int,
    camera_position: wp.vec3,
    colors: wp.array(dtype=wp.vec3),
    adj_colors: wp.array(dtype=wp.vec3),
    adj_means: wp.array(dtype=wp.vec3),
    adj_coeffs: wp.array2d(dtype=wp.vec3),
):
    """Adjoint of :func:`evaluate_sh_colors_kernel`: adds ∂L/∂c_k = Y_k(d) g and ∂L/∂mean = (I − d dᵀ) ∇_d / |mean −
    camera| to the gradients, with g = ∂L/∂colour where the colour was not clamped at 0 and
    ∇_d = Σ_k (c_k · g) ∇Y_k(d). The camera position gets no gradient. An empty ``adj_means`` or ``adj_coeffs``
    (an input that takes no gradient) is skipped."""
    i = wp.tid()
    offset = means[i] - camera_position
    distance = wp.length(offset)
    direction = view_direction(means[i], camera_position)
    color = colors[i]
    g = adj_colors[i]
    g = wp.vec3(
        wp.where(color[0] > 0.0, g[0], 0.0), wp.where(color[1] > 0.0, g[1], 0.0), wp.where(color[2] > 0.0, g[2], 0.0)
    )
    add_to_coefficient(adj_coeffs, i, 0, SH_C0 * g)
    grad_direction = wp.vec3(0.0, 0.0, 0.0)
    if degree > 0:
        band1 = sh_band1(direction)
        w1 = wp.vec3(0.0)
        for k in range(3):
            add_to_coefficient(adj_coeffs, i, 1 + k, band1[k] * g)
            w1[k] = wp.dot(coeffs[i, 1 + k], g)
        grad_direction += sh_band1_gradient(direction, w1)
        if degree > 1:
            band2 = sh_band2(direction)
            w2 = vec5(0.0)
            for k in range(5):
                add_to_coefficient(adj_coeffs, i, 4 + k, band2[k] * g)
                w2[k] = wp.dot(coeffs[i, 4 + k], g)
            grad_direction += sh_band2_gradient(direction, w2)
            if degree > 2:
                band3 = sh_band3(direction)
                w3 = vec7(0.0)
                for k in range(7):
                    add_to_coefficient(adj_coeffs, i, 9 + k, band3[k] * g)
                    w3[k] = wp.dot(coeffs[i, 9 + k], g)
                grad_direction += sh_band3_gradient(direction, w3)
    if distance > 1.0e-20 and adj_means.shape[0] > 0:
        adj_means[i] = adj_means[i] + (grad_direction - direction * wp.dot(direction, grad_direction)) / distance
