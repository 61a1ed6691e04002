"""EWA projection of 3D Gaussians into an OpenCV pinhole camera, and their tile footprint.

Conventions (as gsplat / 3DGS, so images compare): camera frame x right, y down, z forward; pixel (i, j)
has its centre at (i + 0.5, j + 0.5); u = fx·x/z + cx. The 2D covariance is Σ2D = J R Σ Rᵀ Jᵀ + 0.3·I
(Zwicker et al. 2001 EWA splatting; the +0.3 low-pass is 3DGS's), with the perspective Jacobian J evaluated at
the centre after clamping x/z and y/z to the field of view widened by 30 % on each side (gsplat's
``persp_proj``; 1.3× the half-FOV for a centred principal point).

A Gaussian contributes to a pixel only where α = o·exp(−½ dᵀ Σ2D⁻¹ d) >= 1/255, i.e. inside the ellipse
dᵀ Σ2D⁻¹ d <= 2 ln(255 o) whose axis-aligned half-extents are sqrt(2 ln(255 o) Σ2D_xx) and
sqrt(2 ln(255 o) Σ2D_yy) (gsplat's opacity-aware extent). Binning by that box is therefore exact: no pixel
with α >= 1/255 is ever cut by the tiling.

The projection kernel is loop-free, so ``wp.Tape`` differentiates it; every branch keeps its math in a safe
domain so that adjoints stay finite for culled splats.
"""

import warp as wp

#: Smallest α composited (1/255), also the opacity below which a splat is culled.
ALPHA_MIN = wp.constant(1.0 / 255.0)
#: Low-pass term added to both diagonal entries of the 2D covariance, pixels².
LOW_PASS_2D = wp.constant(0.3)
#: Square tile side, pixels.
TILE_SIZE = wp.constant(16)

mat23 = wp.types.matrix(shape=(2, 3), dtype=float)

# The projection writes each splat into one record of SPLAT_RECORD_FLOATS floats, 16-byte aligned, as three 16-byte
# vectors: (mean u, v, conic xx, xy), (conic yy, opacity, colour r, g), (colour b, depth, two unused floats). The
# colour kernel fills in the colour (the projection leaves it zero); the compositing kernels read whole records; their
# gradients have the same layout (the compositing backward adds into them, one memset clears them).
#: Floats of one projected splat's record, and of its gradient record.
SPLAT_RECORD_FLOATS = wp.constant(12)
#: 16-byte vectors of one record.
SPLAT_RECORD_VECTORS = wp.constant(3)
#: The sort key of a culled splat: the bits of +inf (after every depth).
CULLED_DEPTH_KEY = wp.constant(0x7F800000)


@wp.func_native(
    """
    union { float f; int i; } bits;
    bits.f = x;
    return bits.i;
"""
)
def float_bits(x: float) -> int:
    """The IEEE-754 bit pattern of ``x`` as an int32 (monotonic in x for x >= 0); no gradient."""


@wp.struct
class PinholeCamera:
    """An OpenCV pinhole camera as the kernels see it.

    Attributes:
        rotation: World-to-camera rotation R (x_cam = R x_world + t).
        translation: World-to-camera translation t.
        position: Camera centre in world space, −Rᵀ t.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        width: Image width, pixels.
        height: Image height, pixels.
        near: Splats whose camera-space depth z is below this are culled.
        far: Splats whose depth is above this are culled.
    """

    rotation: wp.mat33
    translation: wp.vec3
    position: wp.vec3
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float
    far: float


@wp.func
def perspective_jacobian(mean_cam: wp.vec3, camera: PinholeCamera) -> mat23:
    """Jacobian ∂(u, v)/∂(x, y, z) of the pinhole projection at ``mean_cam`` (z > 0), with x/z and y/z
    clamped to 1.3× the image's half field of view (measured from the principal point on each side)."""
    z = mean_cam[2]
    margin_x = 0.3 * 0.5 * float(camera.width) / camera.fx
    margin_y = 0.3 * 0.5 * float(camera.height) / camera.fy
    lim_x_pos = (float(camera.width) - camera.cx) / camera.fx + margin_x
    lim_x_neg = camera.cx / camera.fx + margin_x
    lim_y_pos = (float(camera.height) - camera.cy) / camera.fy + margin_y
    lim_y_neg = camera.cy / camera.fy + margin_y
    tx = z * wp.clamp(mean_cam[0] / z, -lim_x_neg, lim_x_pos)
    ty = z * wp.clamp(mean_cam[1] / z, -lim_y_neg, lim_y_pos)
    inv_z = 1.0 / z
    return mat23(
        camera.fx * inv_z,
        0.0,
        -camera.fx * tx * inv_z * inv_z,
        0.0,
        camera.fy * inv_z,
        -camera.fy * ty * inv_z * inv_z,
    )


@wp.func
def ewa_covariance_2d(mean_cam: wp.vec3, cov_world: wp.mat33, camera: PinholeCamera) -> wp.mat22:
    """Σ2D = J R Σ Rᵀ Jᵀ + 0.3·I, pixels²."""
    jac = perspective_jacobian(mean_cam, camera)
    cov_cam = camera.rotation @ cov_world @ wp.transpose(camera.rotation)
    cov2d = jac @ cov_cam @ wp.transpose(jac)
    return cov2d + wp.mat22(LOW_PASS_2D, 0.0, 0.0, LOW_PASS_2D)


@wp.func
def pixel_span(center: float, half_extent: float, size: int) -> wp.vec2i:
    """Pixels (first, last inclusive) of [0, size) whose centres i + 0.5 lie in center ± half_extent;
    first > last when there is none."""
    lo = wp.ceil(center - half_extent - 0.5)
    hi = wp.floor(center + half_extent - 0.5)
    limit = float(size - 1)
    if hi < 0.0 or lo > limit:
        return wp.vec2i(1, 0)
    return wp.vec2i(int(wp.max(lo, 0.0)), int(wp.min(hi, limit)))


@wp.kernel
def project_gaussians_kernel(
    means: wp.array(dtype=wp.vec3),
    covariances: wp.array(dtype=wp.mat33),
    opacities: wp.array(dtype=float),
    camera: PinholeCamera,
    records: wp.array(dtype=wp.vec4),
    tile_rects: wp.array(dtype=wp.vec4i),
    tile_counts: wp.array(dtype=int),
    depth_keys: wp.array(dtype=int),
    depth_order: wp.array(dtype=int),
):
    """Project splat ``i`` and find the tiles it touches.

    Outputs: ``records`` (``SPLAT_RECORD_VECTORS`` × N vec4) the splat's record: pixel centre (u, v), the inverse
    2D covariance (xx, xy, yy), the opacity (0 for a culled splat), camera-space z, and a zero colour;
    ``tile_rects`` (N) the touched tiles as half-open (x0, y0, x1, y1); ``tile_counts`` (N) (x1−x0)·(y1−y0), 0
    when culled; ``depth_keys`` / ``depth_order`` (the first N entries) the float bits of z (``CULLED_DEPTH_KEY``
    when culled: after every depth) and i, for the depth sort. Culled: z outside [near, far], non-finite values,
    det Σ2D <= 0, opacity < 1/255, or no pixel centre inside the α >= 1/255 box. Culled splats get a zero record,
    rectangle and count.
    """
    i = wp.tid()
    mean_cam = camera.rotation @ means[i] + camera.translation
    z = mean_cam[2]

    mean2d_out = wp.vec2(0.0, 0.0)
    conic_out = wp.vec3(0.0, 0.0, 0.0)
    depth_out = float(0.0)
    opacity_out = float(0.0)
    rect = wp.vec4i(0, 0, 0, 0)
    count = int(0)

    opacity = opacities[i]
    cov_world = covariances[i]
    # every later step stays finite (and so do its adjoints) once these hold
    in_range = z >= camera.near and z <= camera.far and opacity >= ALPHA_MIN
    if in_range and wp.isfinite(mean_cam) and wp.isfinite(cov_world):
        cov2d = ewa_covariance_2d(mean_cam, cov_world, camera)
        a = cov2d[0, 0]
        b = 0.5 * (cov2d[0, 1] + cov2d[1, 0])
        c = cov2d[1, 1]
        det = a * c - b * b
        inv_z = 1.0 / z
        mean2d = wp.vec2(camera.fx * mean_cam[0] * inv_z + camera.cx, camera.fy * mean_cam[1] * inv_z + camera.cy)
        if det > 0.0 and wp.isfinite(mean2d) and wp.isfinite(cov2d) and wp.isfinite(opacity):
            inv_det = 1.0 / det
            # half-extents of the α >= 1/255 ellipse; k² = 2 ln(255 o) >= 0 because o >= 1/255
            k_sq = wp.max(2.0 * wp.log(wp.max(opacity, ALPHA_MIN) / ALPHA_MIN), 1.0e-12)
            half_x = wp.sqrt(k_sq * wp.max(a, 1.0e-12))
            half_y = wp.sqrt(k_sq * wp.max(c, 1.0e-12))
            span_x = pixel_span(mean2d[0], half_x, camera.width)
            span_y = pixel_span(mean2d[1], half_y, camera.height)
            if span_x[0] <= span_x[1] and span_y[0] <= span_y[1]:
                rect = wp.vec4i(
                    span_x[0] / TILE_SIZE, span_y[0] / TILE_SIZE, span_x[1] / TILE_SIZE + 1, span_y[1] / TILE_SIZE + 1
                )
                count = (rect[2] - rect[0]) * (rect[3] - rect[1])
                mean2d_out = mean2d
                conic_out = wp.vec3(c * inv_det, -b * inv_det, a * inv_det)
                depth_out = z
                opacity_out = opacity

    records[SPLAT_RECORD_VECTORS * i] = wp.vec4(mean2d_out[0], mean2d_out[1], conic_out[0], conic_out[1])
    records[SPLAT_RECORD_VECTORS * i + 1] = wp.vec4(conic_out[2], opacity_out, 0.0, 0.0)
    records[SPLAT_RECORD_VECTORS * i + 2] = wp.vec4(0.0, depth_out, 0.0, 0.0)
    tile_rects[i] = rect
    tile_counts[i] = count
    key = CULLED_DEPTH_KEY
    if count > 0:
        key = float_bits(depth_out)
    depth_keys[i] = key
    depth_order[i] = i
