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
host-precomputed constants (``warpcage.deformation.sh_band_solve_table``), stacked as the rows 1..15 of one
(15, S) table.
"""

import warp as wp

from warpcage.kernels.sh import sh_band1, sh_band2, sh_band3

mat53 = wp.types.matrix(shape=(5, 3), dtype=float)
mat73 = wp.types.matrix(shape=(7, 3), dtype=float)


@wp.kernel(enable_backward=False)
def rotate_sh_kernel(
    sh: wp.array2d(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.mat33),
    sample_dirs: wp.array(dtype=wp.vec3),
    band_solve: wp.array2d(dtype=float),
    rotated_sh: wp.array2d(dtype=wp.vec3),
):
    """c'_l = Q_l e per band l with e_s = Σ_k c_k Y_k(Rᵀ d_s): SH (N, K) RGB rotated by each splat's R (N,).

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
