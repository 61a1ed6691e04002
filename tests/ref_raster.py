"""Float64 numpy reference of the Gaussian splat rasterizer: dense (every pixel × every splat), depth-sorted.

Same rules as ``warpcage.rendering`` (and gsplat): OpenCV pinhole, pixel centres at +0.5, EWA projection with
the Jacobian's x/z, y/z clamped to the FOV widened by 30 % per side, +0.3 on the 2D covariance diagonal,
culling z < 0.01, det <= 0, opacity < 1/255; α = min(0.999, o·exp(−½dᵀΣ⁻¹d)), α < 1/255 skipped, stop before
T < 1e-4. No tiles: the rasterizer's tile footprint is exact, so the dense loop must give the same image.

``rasterize_ref`` returns the discrete decisions it made (``Decisions``); passing them back in freezes them, so
the result is a smooth function of the inputs near that point — what central finite differences need.
"""

from __future__ import annotations

import dataclasses

import numpy as np

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1.0e-4
NEAR = 0.01
FAR = 1.0e10
LOW_PASS = 0.3

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis_ref(dirs: np.ndarray, degree: int) -> np.ndarray:
    """Real SH basis Y_k(d) of 3DGS for unit directions (M, 3): shape (M, (degree + 1)²)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    cols = [np.full_like(x, SH_C0)]
    if degree > 0:
        cols += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        cols += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
        ]
    if degree > 2:
        cols += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return np.stack(cols, axis=1)


def sh_colors_ref(means: np.ndarray, sh: np.ndarray, degree: int, camera_position: np.ndarray) -> np.ndarray:
    """Unclamped Σ_k c_k Y_k(dir) + 0.5, shape (N, 3)."""
    offset = means - camera_position
    dirs = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-300)
    basis = sh_basis_ref(dirs, degree)
    k = basis.shape[1]
    return np.einsum("nk,nkc->nc", basis, sh[:, :k]) + 0.5


def project_ref(means: np.ndarray, covs: np.ndarray, camera) -> dict:
    """EWA projection of every splat (no culling): mean2d (N, 2), cov2d (N, 3) as (xx, xy, yy), depth (N,)."""
    rot, trans = camera.rotation, camera.translation
    cam = means @ rot.T + trans
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * cam[:, 0] / z + camera.cx
        v = camera.fy * cam[:, 1] / z + camera.cy
        margin_x = 0.3 * 0.5 * camera.width / camera.fx
        margin_y = 0.3 * 0.5 * camera.height / camera.fy
        tx = z * np.clip(
            cam[:, 0] / z, -(camera.cx / camera.fx + margin_x), (camera.width - camera.cx) / camera.fx + margin_x
        )
        ty = z * np.clip(
            cam[:, 1] / z, -(camera.cy / camera.fy + margin_y), (camera.height - camera.cy) / camera.fy + margin_y
        )
        jac = np.zeros((means.shape[0], 2, 3))
        jac[:, 0, 0] = camera.fx / z
        jac[:, 0, 2] = -camera.fx * tx / z**2
        jac[:, 1, 1] = camera.fy / z
        jac[:, 1, 2] = -camera.fy * ty / z**2
    cov_cam = np.einsum("ij,njk,lk->nil", rot, covs, rot)
    cov2d = np.einsum("nij,njk,nlk->nil", jac, cov_cam, jac)
    xx = cov2d[:, 0, 0] + LOW_PASS
    xy = 0.5 * (cov2d[:, 0, 1] + cov2d[:, 1, 0])
    yy = cov2d[:, 1, 1] + LOW_PASS
    return {"mean2d": np.stack([u, v], axis=1), "cov2d": np.stack([xx, xy, yy], axis=1), "depth": z}


@dataclasses.dataclass
class Decisions:
    """Discrete choices of one reference render, reusable to freeze them.

    Attributes:
        visible: Splats kept by culling, (N,) bool.
        order: Visible splat indices by increasing depth, (V,).
        included: Pair (pixel, k-th splat of ``order``) composited, (H·W, V) bool.
        alpha_clamped: Pair whose α was clamped at 0.999, (H·W, V) bool.
        color_clamped: Colour channels clamped at 0, (N, 3) bool.
    """

    visible: np.ndarray
    order: np.ndarray
    included: np.ndarray
    alpha_clamped: np.ndarray
    color_clamped: np.ndarray


def rasterize_ref(
    means, covs, opacities, sh, camera, sh_degree: int, background=(0.0, 0.0, 0.0), decisions: Decisions | None = None
) -> tuple[dict, Decisions]:
    """Dense float64 render: ({"rgb": (H, W, 3), "alpha": (H, W), "depth": (H, W)}, decisions)."""
    means = np.asarray(means, np.float64)
    covs = np.asarray(covs, np.float64)
    opacities = np.asarray(opacities, np.float64)
    sh = np.asarray(sh, np.float64)
    bg = np.asarray(background, np.float64)
    proj = project_ref(means, covs, camera)
    mean2d, cov2d, z = proj["mean2d"], proj["cov2d"], proj["depth"]
    det = cov2d[:, 0] * cov2d[:, 2] - cov2d[:, 1] ** 2
    raw_colors = sh_colors_ref(means, sh, sh_degree, camera.position)

    if decisions is None:
        with np.errstate(invalid="ignore"):
            visible = (z >= NEAR) & (z <= FAR) & (opacities >= ALPHA_MIN) & (det > 0)
            visible &= np.isfinite(mean2d).all(axis=1) & np.isfinite(cov2d).all(axis=1)
        idx = np.nonzero(visible)[0]
        order = idx[np.argsort(z[idx], kind="stable")]
        color_clamped = raw_colors < 0.0
    else:
        visible, order, color_clamped = decisions.visible, decisions.order, decisions.color_clamped
    colors = np.where(color_clamped, 0.0, raw_colors)

    h, w = camera.height, camera.width
    px, py = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([px.ravel(), py.ravel()], axis=1)  # (P, 2)
    count = order.size
    inv_det = 1.0 / det[order]
    conic = np.stack([cov2d[order, 2] * inv_det, -cov2d[order, 1] * inv_det, cov2d[order, 0] * inv_det], axis=1)
    d = mean2d[order][None, :, :] - pix[:, None, :]  # (P, V, 2)
    power = (
        -0.5 * (conic[None, :, 0] * d[..., 0] ** 2 + conic[None, :, 2] * d[..., 1] ** 2)
        - conic[None, :, 1] * d[..., 0] * d[..., 1]
    )
    raw_alpha = opacities[order][None, :] * np.exp(power)

    if decisions is None:
        alpha_clamped = raw_alpha > ALPHA_MAX
        alpha = np.minimum(raw_alpha, ALPHA_MAX)
        included = np.zeros(alpha.shape, dtype=bool)
        transmittance = np.ones(pix.shape[0])
        done = np.zeros(pix.shape[0], dtype=bool)
        for k in range(count):
            a = alpha[:, k]
            take = (a >= ALPHA_MIN) & (power[:, k] <= 0.0) & ~done
            next_t = transmittance * (1.0 - a)
            stop = take & (next_t < T_MIN)
            done |= stop
            take &= ~stop
            included[:, k] = take
            transmittance = np.where(take, next_t, transmittance)
    else:
        included, alpha_clamped = decisions.included, decisions.alpha_clamped
        alpha = np.where(alpha_clamped, ALPHA_MAX, raw_alpha)

    rgb = np.zeros((pix.shape[0], 3))
    depth = np.zeros(pix.shape[0])
    transmittance = np.ones(pix.shape[0])
    for k in range(count):
        a = np.where(included[:, k], alpha[:, k], 0.0)
        weight = a * transmittance
        rgb += weight[:, None] * colors[order[k]][None, :]
        depth += weight * z[order[k]]
        transmittance = transmittance * (1.0 - a)
    rgb += transmittance[:, None] * bg[None, :]
    out = {"rgb": rgb.reshape(h, w, 3), "alpha": (1.0 - transmittance).reshape(h, w), "depth": depth.reshape(h, w)}
    return out, Decisions(visible, order, included, alpha_clamped, color_clamped)


def min_threshold_margin(means, covs, opacities, camera) -> float:
    """Smallest relative distance of any (pixel, splat) α from the 1/255 cut, for building test scenes
    whose decisions are robust to float32 rounding."""
    proj = project_ref(np.asarray(means, np.float64), np.asarray(covs, np.float64), camera)
    det = proj["cov2d"][:, 0] * proj["cov2d"][:, 2] - proj["cov2d"][:, 1] ** 2
    keep = (proj["depth"] >= NEAR) & (det > 0)
    if not keep.any():
        return np.inf
    c = proj["cov2d"][keep]
    conic = np.stack([c[:, 2], -c[:, 1], c[:, 0]], axis=1) / det[keep][:, None]
    h, w = camera.height, camera.width
    px, py = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([px.ravel(), py.ravel()], axis=1)
    d = proj["mean2d"][keep][None] - pix[:, None]
    power = (
        -0.5 * (conic[None, :, 0] * d[..., 0] ** 2 + conic[None, :, 2] * d[..., 1] ** 2)
        - conic[None, :, 1] * d[..., 0] * d[..., 1]
    )
    alpha = np.asarray(opacities, np.float64)[keep][None] * np.exp(power)
    return float(np.min(np.abs(alpha / ALPHA_MIN - 1.0)))
