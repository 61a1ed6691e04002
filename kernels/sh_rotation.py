"""Rotation of real spherical-harmonic coefficients (bands 1–3) in the 3DGS basis and sign convention.

Basis (graphdeco-inria gaussian-splatting ``sh_utils.py``; colour = Σ_k c_k Y_k(d) + 0.5):

    band 1: -C1 y, C1 z, -C1 x
    band 2: C2₀ xy, C2₁ yz, C2₂ (2z² - x² - y²), C2₃ xz, C2₄ (x² - y²)
    band 3: C3₀ y(3x² - y²), C3₁ xyz, C3₂ y(4z² - x² - y²), C3₃ z(2z² - 3x² - 3y²),
            C3₄ x(4z² - x² - y²), C3₅ z(x² - y²), C3₆ x(x² - 3y²)

A splat rotated by R must show in direction d the colour it showed in Rᵀd, so the new coefficients c' satisfy
Σ c'_k Y_k(d) = Σ c_k Y_k(Rᵀ d) for every d. Each band is closed under rotation, so it suffices to match the
function at S ≥ 2l + 1 fixed sample directions d_s: with e_s = Σ_k c_k Y_k(Rᵀ d_s) (old function, rotated
samples) and B_l = [Y_l(d_1) … Y_l(d_S)], c'_l = pinv(B_lᵀ) e. The pseudo-inverses Q_l = pinv(B_lᵀ) are
host-precomputed constants (``warpcage.deform``), stacked as the rows 1..15 of one (15, S) table.
"""

import warp as wp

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

vec5 = wp.types.vector(length=5, dtype=wp.float32)
vec7 = wp.types.vector(length=7, dtype=wp.float32)
mat53 = wp.types.matrix(shape=(5, 3), dtype=wp.float32)
mat73 = wp.types.matrix(shape=(7, 3), dtype=wp.float32)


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
    return vec5(SH_C2_0 * x * y, SH_C2_1 * y * z, SH_C2_2 * (2.0 * z * z - x * x - y * y), SH_C2_3 * x * z,
                SH_C2_4 * (x * x - y * y))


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


@wp.kernel(enable_backward=False)
def rotate_sh_kernel(
    sh: wp.array2d(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    sample_dirs: wp.array(dtype=wp.vec3),
    band_solve: wp.array2d(dtype=float),
    rotated_sh: wp.array2d(dtype=wp.vec3),
):
    """Rotate each splat's SH (N, K) RGB coefficients by its rotation R (N,) mat33 into ``rotated_sh`` (N, K).

    ``sample_dirs`` (S,) unit directions d_s; ``band_solve`` (15, S): row k - 1 holds Q_l[k, :] for the
    coefficient k of band l. The DC term (k = 0) is copied. K is 1, 4, 9 or 16.
    """
    n = wp.tid()
    num_coeffs = sh.shape[1]
    rotated_sh[n, 0] = sh[n, 0]
    if num_coeffs < 4:
        return
    rot_t = wp.transpose(rotations[n])
    acc1 = wp.mat33()
    acc2 = mat53()
    acc3 = mat73()
    for s in range(sample_dirs.shape[0]):
        d = rot_t @ sample_dirs[s]
        y1 = sh_band1(d)
        e1 = y1[0] * sh[n, 1] + y1[1] * sh[n, 2] + y1[2] * sh[n, 3]
        for k in range(3):
            acc1[k] = acc1[k] + band_solve[k, s] * e1
        if num_coeffs >= 9:
            y2 = sh_band2(d)
            e2 = wp.vec3()
            for k in range(5):
                e2 += y2[k] * sh[n, 4 + k]
            for k in range(5):
                acc2[k] = acc2[k] + band_solve[3 + k, s] * e2
        if num_coeffs >= 16:
            y3 = sh_band3(d)
            e3 = wp.vec3()
            for k in range(7):
                e3 += y3[k] * sh[n, 9 + k]
            for k in range(7):
                acc3[k] = acc3[k] + band_solve[8 + k, s] * e3
    for k in range(3):
        rotated_sh[n, 1 + k] = acc1[k]
    if num_coeffs >= 9:
        for k in range(5):
            rotated_sh[n, 4 + k] = acc2[k]
    if num_coeffs >= 16:
        for k in range(7):
            rotated_sh[n, 9 + k] = acc3[k]
