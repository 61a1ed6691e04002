"""Tests of the differentiable splat rasterizer against the float64 dense reference in ``ref_raster.py``."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from PIL import Image
from ref_raster import min_threshold_margin, project_ref, rasterize_ref

from warpcage import Camera, GaussianSplats, SplatDataError, WarpcageError
from warpcage.image_losses import launch_per_pixel
from warpcage.images import depth_to_unit, write_png
from warpcage.kernels import raster as raster_kernels
from warpcage.kernels.projection import ALPHA_MIN
from warpcage.parallel import whole_warps
from warpcage.rendering import Rasterizer, rasterize, render
from warpcage.rotation import quat_wxyz_to_matrix

BACKGROUND = (0.1, 0.25, 0.4)


def random_splats(rng, n, *, degree=3, k=None, spread=1.0, scale=(0.08, 0.25), logit=(-1.5, 0.8), sh_std=0.2):
    """Random splats in a cube of half-side ``spread`` around the origin."""
    k = (degree + 1) ** 2 if k is None else k
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    sh = rng.normal(size=(n, k, 3)) * sh_std
    return GaussianSplats(
        rng.uniform(-spread, spread, (n, 3)),
        quats,
        np.log(rng.uniform(scale[0], scale[1], (n, 3))),
        rng.uniform(logit[0], logit[1], n),
        sh,
    )


def camera(width=40, height=32, eye=(0.3, 0.2, -4.0)) -> Camera:
    return Camera.look_at(eye, [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], width, height, 50.0)


def host_inputs(splats: GaussianSplats) -> dict:
    """The exact float32 values the device sees, as float64 reference inputs."""
    return {
        "means": splats.means.astype(np.float64),
        "covs": splats.covariances().astype(np.float32).astype(np.float64),
        "opacities": splats.opacities.astype(np.float64),
        "sh": splats.sh.astype(np.float64),
    }


def device_inputs(host: dict, device, requires_grad=False):
    kw = {"device": device, "requires_grad": requires_grad}
    return (
        wp.array(host["means"].astype(np.float32), dtype=wp.vec3, **kw),
        wp.array(host["covs"].astype(np.float32), dtype=wp.mat33, **kw),
        wp.array(host["opacities"].astype(np.float32), dtype=wp.float32, **kw),
        wp.array(host["sh"].astype(np.float32), dtype=wp.vec3, **kw),
    )


def reference(host: dict, cam: Camera, degree: int, background=BACKGROUND, decisions=None):
    return rasterize_ref(
        host["means"], host["covs"], host["opacities"], host["sh"], cam, degree, background, decisions=decisions
    )


def assert_images_close(out, ref, atol=2e-5):
    img = out.numpy()
    np.testing.assert_allclose(img.rgb, ref["rgb"], atol=atol, rtol=0)
    np.testing.assert_allclose(img.alpha, ref["alpha"], atol=atol, rtol=0)
    np.testing.assert_allclose(img.depth, ref["depth"], atol=atol * max(1.0, np.abs(ref["depth"]).max()), rtol=0)


# ---------------------------------------------------------------- forward
@pytest.mark.parametrize("n, width, height, seed", [(30, 40, 32, 0), (200, 37, 29, 1), (120, 24, 48, 2)])
def test_forward_matches_dense_reference(device, n, width, height, seed):
    rng = np.random.default_rng(seed)
    splats = random_splats(rng, n)
    cam = camera(width, height)
    host = host_inputs(splats)
    # the scene's α values keep clear of the 1/255 cut by far more than float32 rounding
    assert min_threshold_margin(host["means"], host["covs"], host["opacities"], cam) > 1e-6
    out = rasterize(*device_inputs(host, device), cam, sh_degree=3, background=BACKGROUND)
    ref, _ = reference(host, cam, 3)
    assert ref["alpha"].max() > 0.5  # the scene really covers the image
    assert_images_close(out, ref)
    assert out.num_intersections == int(out.tile_counts.numpy().sum())


@pytest.mark.parametrize("degree, k", [(0, 1), (1, 4), (2, 9), (3, 16), (0, 16), (1, 9), (2, 16)])
def test_sh_degrees(device, degree, k):
    rng = np.random.default_rng(10 + degree)
    splats = random_splats(rng, 40, k=k, sh_std=0.4)
    cam = camera(32, 24, eye=(1.5, -0.5, -3.5))
    host = host_inputs(splats)
    out = rasterize(*device_inputs(host, device), cam, sh_degree=degree, background=BACKGROUND)
    ref, _ = reference(host, cam, degree)
    assert_images_close(out, ref)
    # colours from SH before compositing, including the clamp at zero
    from ref_raster import sh_colors_ref

    raw = sh_colors_ref(host["means"], host["sh"], degree, cam.position)
    np.testing.assert_allclose(out.colors.numpy(), np.maximum(raw, 0.0), atol=2e-6)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("layout", ["contiguous", "strided view"])
def test_sh_colour_kernels_and_adjoint_match_the_float64_reference(device, degree, layout):
    """The colour kernels on their own, over 300 splats (blocks of 4, 4 and 2 warps, the last warp part full: on
    CUDA each warp of the adjoint stages its rows in shared memory), 16 coefficients a row whatever the degree, the
    coefficients and their gradients also as strided views of wider rows (whose other columns stay untouched):
    colours, and the adjoint added to non-zero gradients, against float64 (coefficients: Y_k g; centres: central
    differences of the reference)."""
    from ref_raster import sh_basis_ref, sh_colors_ref

    from warpcage.kernels import sh as sh_kernels

    rng = np.random.default_rng(40 + degree)
    n, k_total = 300, 16
    means = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32).astype(np.float64)
    sh = rng.normal(size=(n, k_total, 3)).astype(np.float32).astype(np.float64)
    eye = np.array([0.3, -0.2, -3.0])
    adj_colors = rng.normal(size=(n, 3)).astype(np.float32).astype(np.float64)
    start_means = rng.normal(size=(n, 3)).astype(np.float32)
    start_sh = rng.normal(size=(n, k_total, 3)).astype(np.float32)

    padding = rng.normal(size=(n, 4, 3)).astype(np.float32)

    def coefficient_array(values: np.ndarray) -> wp.array:
        if layout == "contiguous":
            return wp.array(values.astype(np.float32), dtype=wp.vec3, device=device)
        wide = np.concatenate([padding[:, :2], values.astype(np.float32), padding[:, 2:]], axis=1)  # columns 2 … 17
        return wp.array(wide, dtype=wp.vec3, device=device)[:, 2:18]

    def assert_padding_untouched(view: wp.array) -> None:
        if layout != "contiguous":
            whole = wp.array(ptr=view.ptr - 2 * 12, shape=(n, k_total + 4), dtype=wp.vec3, device=device).numpy()
            np.testing.assert_array_equal(whole[:, :2], padding[:, :2])
            np.testing.assert_array_equal(whole[:, 18:], padding[:, 2:])

    sh_device = coefficient_array(sh)
    means_device = wp.array(means.astype(np.float32), dtype=wp.vec3, device=device)
    colors = wp.zeros(n, dtype=wp.vec3, device=device)
    launch = {"dim": (n + 31) // 32 * 32, "block_dim": sh_kernels.SH_BLOCK_THREADS, "device": device}
    camera_position = wp.vec3(*eye)
    wp.launch(
        sh_kernels.evaluate_sh_colors_kernel,
        inputs=[means_device, sh_device, degree, camera_position],
        outputs=[colors],
        **launch,
    )
    raw = sh_colors_ref(means, sh, degree, eye)
    np.testing.assert_allclose(colors.numpy(), np.maximum(raw, 0.0), atol=2e-6, rtol=0)
    assert (raw < 0).any() and (raw > 0).any()  # the clamp is exercised

    g = adj_colors * (raw > 0)
    dirs = (means - eye) / np.linalg.norm(means - eye, axis=1, keepdims=True)
    basis = sh_basis_ref(dirs, degree)
    expected_sh = start_sh.astype(np.float64).copy()
    expected_sh[:, : basis.shape[1]] += basis[:, :, None] * g[:, None, :]
    step, fd = 1e-6, np.zeros((n, 3))
    for axis in range(3):
        shift = np.zeros(3)
        shift[axis] = step
        change = sh_colors_ref(means + shift, sh, degree, eye) - sh_colors_ref(means - shift, sh, degree, eye)
        fd[:, axis] = (change * g).sum(axis=1) / (2 * step)
    for with_means in (True, False):
        adj_means = wp.array(start_means, dtype=wp.vec3, device=device) if with_means else None
        adj_sh = coefficient_array(start_sh)
        wp.launch(
            sh_kernels.evaluate_sh_colors_backward_kernel,
            inputs=[
                means_device,
                sh_device,
                degree,
                camera_position,
                colors,
                wp.array(adj_colors.astype(np.float32), dtype=wp.vec3, device=device),
            ],
            outputs=[adj_means, adj_sh],
            **launch,
        )
        np.testing.assert_allclose(adj_sh.numpy(), expected_sh, atol=2e-6, rtol=0)
        assert_padding_untouched(adj_sh)
        if with_means:
            np.testing.assert_allclose(adj_means.numpy(), start_means + fd, atol=1e-5, rtol=0)


def test_empty_scene_gives_background(device):
    cam = camera(20, 18)
    empty = {
        "means": np.zeros((0, 3)),
        "covs": np.zeros((0, 3, 3)),
        "opacities": np.zeros(0),
        "sh": np.zeros((0, 4, 3)),
    }
    arrays = device_inputs(empty, device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=1, background=BACKGROUND)
    tape.backward(grads={out.rgb: wp.ones((18, 20), dtype=wp.vec3, device=device)})
    img = out.numpy()
    np.testing.assert_array_equal(img.rgb, np.broadcast_to(np.float32(BACKGROUND), (18, 20, 3)))
    np.testing.assert_array_equal(img.alpha, 0.0)
    np.testing.assert_array_equal(img.depth, 0.0)
    assert out.num_intersections == 0


def test_single_splat(device):
    host = {
        "means": np.array([[0.05, -0.1, 0.3]]),
        "covs": np.diag([0.04, 0.01, 0.02])[None],
        "opacities": np.array([0.8]),
        "sh": np.array([[[0.3, -0.2, 0.1]]]),
    }
    cam = camera(33, 27)
    out = rasterize(*device_inputs(host, device), cam, sh_degree=0, background=BACKGROUND)
    ref, _ = reference(host, cam, 0)
    assert_images_close(out, ref)
    assert ref["alpha"].max() > 0.6


def test_background_fills_uncovered_pixels(device):
    host = {
        "means": np.array([[0.0, 0.0, 0.0]]),
        "covs": (np.eye(3) * 1e-4)[None],
        "opacities": np.array([0.9]),
        "sh": np.zeros((1, 1, 3)),
    }
    cam = camera(48, 20)
    img = rasterize(*device_inputs(host, device), cam, sh_degree=0, background=(0.2, 0.5, 0.7)).numpy()
    far = img.alpha == 0.0
    assert far.sum() > 0.9 * far.size
    np.testing.assert_array_equal(img.rgb[far], np.broadcast_to(np.float32([0.2, 0.5, 0.7]), (far.sum(), 3)))
    assert img.depth[far].max() == 0.0


def test_opaque_stack_clamps_alpha_and_stops_early(device):
    """Opaque splats piled along the view axis: α clamps at 0.999 and T drops below 1e-4."""
    n = 8
    host = {
        "means": np.stack([np.zeros(n), np.zeros(n), np.linspace(-1.0, 1.0, n)], axis=1),
        "covs": np.repeat((np.eye(3) * 0.3**2)[None], n, axis=0),
        "opacities": np.full(n, 0.9999),
        "sh": np.random.default_rng(3).normal(size=(n, 1, 3)) * 0.3,
    }
    cam = camera(25, 25, eye=(0.0, 0.0, -4.0))  # odd size: the splats' centres fall on a pixel centre
    out = rasterize(*device_inputs(host, device), cam, sh_degree=0, background=BACKGROUND)
    ref, decisions = reference(host, cam, 0)
    assert decisions.alpha_clamped.any()
    assert (decisions.included.sum(axis=1) < n).any()  # some pixels stopped before the last splat
    assert_images_close(out, ref)
    # T stops just above 1e-4: coverage exceeds one splat's 0.999 but never reaches 1 − 1e-4
    assert 0.999 < out.numpy().alpha.max() <= 1.0 - 1e-4 + 1e-7


def test_equal_depths_composite_in_index_order(device):
    """Splats at one depth composite in index order, across tiles (the binning sorts by depth, then by tile,
    both stably), as in the reference."""
    rng = np.random.default_rng(31)
    n = 12
    means = np.c_[rng.uniform(-0.6, 0.6, (n, 2)), np.zeros(n)]  # all at depth 4 from the camera
    host = {
        "means": means,
        "covs": np.repeat((np.eye(3) * 0.25**2)[None], n, axis=0),
        "opacities": np.full(n, 0.7),
        "sh": rng.normal(size=(n, 1, 3)),
    }
    cam = camera(40, 40, eye=(0.0, 0.0, -4.0))
    out = rasterize(*device_inputs(host, device), cam, sh_degree=0, background=BACKGROUND)
    depths = out.depths.numpy()
    assert np.ptp(depths[depths > 0]) == 0.0  # the ties are exact
    ref, _ = reference(host, cam, 0)
    assert_images_close(out, ref)


# ---------------------------------------------------------------- edge cases
def test_degenerate_and_out_of_view_splats_are_safe(device):
    rng = np.random.default_rng(4)
    normal = host_inputs(random_splats(rng, 12, degree=1))
    cam = camera(40, 32, eye=(0.0, 0.0, -4.0))
    rot = cam.rotation
    eye = cam.position

    def world(cam_point):  # camera-space point -> world
        return rot.T @ np.asarray(cam_point, float) + eye

    special_means = [
        world([0.0, 0.0, -1.0]),  # behind the camera
        world([0.0, 0.0, 0.005]),  # in front of the camera but before the near plane
        world([0.01, 0.0, 0.03]),  # just past the near plane: enormous footprint, larger than the image
        world([50.0, 0.0, 3.0]),  # far outside the image
        world([0.0, 0.0, 2.0]),  # zero opacity
        world([0.2, 0.1, 3.5]),  # zero covariance (becomes the 0.3 px² low-pass blob)
        world([-0.3, 0.2, 3.8]),  # rank-1 covariance
        world([0.1, -0.1, 4.0]),  # NaN covariance
        world([0.0, 0.3, 3.0]),  # negative definite covariance
        eye,  # at the camera centre
        world([0.0, 0.0, 6.0]),  # huge splat, covers every tile
    ]
    m = len(special_means)
    covs = np.repeat((np.eye(3) * 0.05**2)[None], m, axis=0)
    covs[2] = np.eye(3) * 0.01**2
    covs[5] = 0.0
    covs[6] = np.outer([1.0, 2.0, 0.5], [1.0, 2.0, 0.5]) * 0.01
    covs[7] = np.nan
    covs[8] = -np.eye(3) * 0.04
    covs[10] = np.eye(3) * 3.0**2
    opac = np.full(m, 0.6)
    opac[4] = 0.0
    opac[10] = 0.3
    host = {
        "means": np.concatenate([normal["means"], np.array(special_means)]),
        "covs": np.concatenate([normal["covs"], covs]),
        "opacities": np.concatenate([normal["opacities"], opac]),
        "sh": np.concatenate([normal["sh"], rng.normal(size=(m, 4, 3)) * 0.2]),
    }
    arrays = device_inputs(host, device, requires_grad=True)
    h, w = cam.height, cam.width
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=1, background=BACKGROUND)
    tape.backward(
        grads={
            out.rgb: wp.ones((h, w), dtype=wp.vec3, device=device),
            out.alpha: wp.ones((h, w), dtype=float, device=device),
            out.depth: wp.ones((h, w), dtype=float, device=device),
        }
    )
    img = out.numpy()
    for image in (img.rgb, img.alpha, img.depth):
        assert np.all(np.isfinite(image))
    ref, _ = reference(host, cam, 1)
    assert_images_close(out, ref, atol=5e-5)
    base = len(normal["means"])
    counts = out.tile_counts.numpy()[base:]
    num_tiles = ((w + 15) // 16) * ((h + 15) // 16)
    assert list(counts[[0, 1, 3, 4, 7, 9]]) == [0] * 6
    assert counts[2] == num_tiles and counts[10] == num_tiles
    assert counts[5] > 0 and counts[6] > 0
    grads = [arrays[0].grad.numpy(), arrays[1].grad.numpy(), arrays[2].grad.numpy(), arrays[3].grad.numpy()]
    for g in grads:
        assert np.all(np.isfinite(g))
    for culled in (0, 1, 3, 4, 7, 9):
        for g in grads:
            assert not np.any(g[base + culled]), f"culled splat {culled} got a gradient"
    assert np.any(grads[0][base + 10])  # the huge splat is differentiable


# ---------------------------------------------------------------- gradients
def _frozen_loss(host, cam, degree, decisions, weights, background=BACKGROUND):
    ref, _ = reference(host, cam, degree, background, decisions=decisions)
    return sum(float((ref[key] * weights[key]).sum()) for key in weights)


def _check_gradients(host, grads, cam, degree, weights, rng, *, directions=3, entries=4, rtol=1e-4):
    """Directional and per-entry central differences of the frozen-decision float64 loss vs ``grads``."""
    _, decisions = reference(host, cam, degree)
    step = 1e-6
    for name in ("means", "covs", "opacities", "sh"):
        value, grad = host[name], grads[name]
        probes = [rng.normal(size=value.shape) for _ in range(directions)]
        for flat in rng.choice(value.size, size=min(entries, value.size), replace=False):
            probe = np.zeros(value.size)
            probe[flat] = 1.0
            probes.append(probe.reshape(value.shape))
        for probe in probes:
            plus = dict(host, **{name: value + step * probe})
            minus = dict(host, **{name: value - step * probe})
            fd = (
                _frozen_loss(plus, cam, degree, decisions, weights)
                - _frozen_loss(minus, cam, degree, decisions, weights)
            ) / (2 * step)
            analytic = float((grad * probe).sum())
            scale = np.abs(grad).max() * np.abs(probe).sum() + 1e-12
            # float32 accumulation error scales with the largest gradient entries, hence the absolute term
            assert abs(analytic - fd) <= rtol * abs(fd) + 1e-5 * scale, (name, analytic, fd)


@pytest.mark.parametrize("outputs", [("rgb",), ("alpha",), ("depth",), ("rgb", "alpha", "depth")])
def test_gradients_match_finite_differences(device, outputs):
    rng = np.random.default_rng(5)
    splats = random_splats(rng, 30)
    cam = camera(40, 32)
    host = host_inputs(splats)
    h, w = cam.height, cam.width
    weights = {"rgb": rng.normal(size=(h, w, 3)), "alpha": rng.normal(size=(h, w)), "depth": rng.normal(size=(h, w))}
    weights = {key: weights[key] for key in outputs}
    arrays = device_inputs(host, device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=3, background=BACKGROUND)
    dtype = {"rgb": wp.vec3, "alpha": wp.float32, "depth": wp.float32}
    tape.backward(
        grads={
            getattr(out, key): wp.array(weights[key].astype(np.float32), dtype=dtype[key], device=device)
            for key in outputs
        }
    )
    grads = {
        "means": arrays[0].grad.numpy().astype(np.float64),
        "covs": arrays[1].grad.numpy().astype(np.float64),
        "opacities": arrays[2].grad.numpy().astype(np.float64),
        "sh": arrays[3].grad.numpy().astype(np.float64),
    }
    for key in ("means", "covs", "opacities"):
        assert np.abs(grads[key]).max() > 0.0
    _check_gradients(host, grads, cam, 3, weights, rng)


def test_gradients_flow_to_the_inputs_that_take_them_only(device):
    """The colours' backward adds to whichever of means and SH require grad; the other is left alone."""
    rng = np.random.default_rng(12)
    host = host_inputs(random_splats(rng, 40))
    cam = camera(24, 20)
    grads = {}
    for name, wanted in (("both", (True, True)), ("sh", (False, True)), ("means", (True, False))):
        arrays = list(device_inputs(host, device))
        for index, wants in zip((0, 3), wanted):
            arrays[index] = wp.array(
                arrays[index].numpy(), dtype=arrays[index].dtype, device=device, requires_grad=wants
            )
        tape = wp.Tape()
        with tape:
            out = rasterize(*arrays, cam, sh_degree=3, background=BACKGROUND)
        tape.backward(grads={out.rgb: wp.ones((cam.height, cam.width), dtype=wp.vec3, device=device)})
        grads[name] = [None if a.grad is None else a.grad.numpy() for a in (arrays[0], arrays[3])]
    assert grads["sh"][0] is None and grads["means"][1] is None
    assert np.abs(grads["both"][1]).max() > 0 and np.abs(grads["both"][0]).max() > 0
    # equal bit for bit on the CPU; on CUDA the compositing atomics add in any order: a few float32 ulp of the
    # largest terms, which is more than 1e-6 relative for an entry whose terms nearly cancel
    for index, name in ((1, "sh"), (0, "means")):
        both = grads["both"][index]
        tolerance = 1e-6 * np.abs(both).max() if wp.get_device(device).is_cuda else 0.0
        np.testing.assert_allclose(grads[name][index], both, rtol=0.0, atol=tolerance)


@wp.kernel(module="unique", module_options={"fast_math": True})  # built as the raster module is on CUDA
def alpha_reach_kernel(
    conics: wp.array[wp.vec3],
    opacities: wp.array[float],
    offsets: wp.array[wp.vec2],
    taken: wp.array[int],
    reach: wp.array[float],
):
    i = wp.tid()
    power = raster_kernels.gaussian_exponent(conics[i], offsets[i])
    a = wp.min(raster_kernels.ALPHA_MAX, opacities[i] * wp.exp(power))
    taken[i] = int(power <= 0.0 and power >= raster_kernels.LOG_ALPHA_MIN and a >= ALPHA_MIN)
    reach[i] = raster_kernels.alpha_reach_y(conics[i], opacities[i])


def test_alpha_reach_bounds_every_composited_pixel_and_is_tight(device):
    """A backward warp skips a splat when its rows lie farther than ``alpha_reach_y`` from the centre, so every
    offset that the float32 pixel test takes (α >= 1/255) must lie within it — also for thin splats seen edge-on
    (up to ~1500:1, where the conic's float32 terms cancel and the test takes offsets outside the exact ellipse).
    Conics are inverted in float32 as the projection does; the offsets lie around the ellipse's highest point, on
    the line where the exponent peaks for each height (x = −xy·y / xx), and at random. The reach stays within
    0.2 % + 0.02 px of the exact half-height sqrt(2 ln(255 o) Σ_yy) for splats of moderate anisotropy."""
    rng = np.random.default_rng(23)
    n = 30_000
    angle = rng.uniform(0.0, np.pi, n)
    major = np.exp(rng.uniform(np.log(0.3), np.log(800.0), n))  # σ in pixels
    minor = np.minimum(major, np.exp(rng.uniform(np.log(0.3), np.log(40.0), n)))
    rotation = np.stack([np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)], axis=1).reshape(n, 2, 2)
    covariance = (
        rotation @ (np.stack([major, minor], axis=1)[:, :, None] ** 2 * np.eye(2)) @ rotation.transpose(0, 2, 1)
    )
    covariance = (covariance + 0.3 * np.eye(2)).astype(np.float32)  # the projection's low-pass, in float32
    a, b, c = covariance[:, 0, 0], covariance[:, 0, 1], covariance[:, 1, 1]
    det = a * c - b * b
    conic = np.stack([c / det, -b / det, a / det], axis=1).astype(np.float32)  # as project_gaussians_kernel
    opacity = np.exp(rng.uniform(np.log(1.0 / 255.0), 0.0, n)).astype(np.float32)
    k = np.sqrt(2.0 * np.log(np.maximum(255.0 * opacity.astype(np.float64), 1.0)))
    sigma_yy = conic[:, 0].astype(np.float64) / (
        conic[:, 0].astype(np.float64) * conic[:, 2] - conic[:, 1].astype(np.float64) ** 2
    )
    exact = k * np.sqrt(sigma_yy)
    height = exact[:, None] * rng.uniform(0.98, 1.3, (n, 4)) * rng.choice([-1.0, 1.0], (n, 4))
    along = -(conic[:, 1] / conic[:, 0])[:, None] * height  # where the exponent peaks at that height
    ridge = np.stack([along, height], axis=2).reshape(-1, 2)
    random = rng.normal(size=(n, 2)) * (1.5 * np.sqrt(np.stack([a, c], axis=1)))
    offsets = np.concatenate([ridge, random]).astype(np.float32)
    conics = np.concatenate([np.repeat(conic, 4, axis=0), conic])
    opacities = np.concatenate([np.repeat(opacity, 4), opacity])
    m = len(offsets)
    taken = wp.zeros(m, dtype=int, device=device)
    reach = wp.zeros(m, dtype=float, device=device)
    wp.launch(
        alpha_reach_kernel,
        dim=m,
        inputs=[
            wp.array(conics, dtype=wp.vec3, device=device),
            wp.array(opacities, dtype=float, device=device),
            wp.array(offsets, dtype=wp.vec2, device=device),
            taken,
            reach,
        ],
        device=device,
    )
    taken_np, reach_np = taken.numpy().astype(bool), reach.numpy()
    assert taken_np[: 4 * n].mean() > 0.05 and taken_np[4 * n :].mean() > 0.1  # the probes reach the boundary
    outside = taken_np & (np.abs(offsets[:, 1]) > reach_np)
    assert not outside.any(), f"{outside.sum()} taken offsets beyond the reach, e.g. {offsets[outside][:3]}"
    moderate = np.maximum(major, minor) / minor < 20.0
    reach_of_splat = reach_np[4 * n :]
    assert np.all(reach_of_splat >= exact)
    assert np.all(reach_of_splat[moderate] <= exact[moderate] * 1.002 + 0.02)


@pytest.mark.parametrize("wall", [False, True])
def test_tiles_of_several_batches_match_the_reference(device, wall):
    """Over 256 splats per tile, so compositing walks several batches (staged in shared memory on CUDA); with a
    wall of opaque splats behind the first 300, pixels stop early in the second batch."""
    rng = np.random.default_rng(11)
    n = 640
    splats = random_splats(rng, n, degree=1, spread=1.0, scale=(0.3, 0.6), logit=(-4.5, -3.5))
    host = host_inputs(splats)
    cam = camera(16, 16)  # one tile
    if wall:  # splats 300.. sit behind the rest (3.8 units from the eye, the others ~4) and are nearly opaque
        order = np.argsort(-(host["means"] @ np.array([0.3, 0.2, -4.0])))  # nearest first
        host["means"] = host["means"][order]
        host["covs"] = host["covs"][order]
        host["sh"] = host["sh"][order]
        host["opacities"] = host["opacities"].copy()
        host["opacities"][300:] = 0.9
    h, w = cam.height, cam.width
    weights = {"rgb": rng.normal(size=(h, w, 3)), "alpha": rng.normal(size=(h, w)), "depth": rng.normal(size=(h, w))}
    arrays = device_inputs(host, device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=1, background=BACKGROUND)
    assert out.num_intersections > 2 * 256  # the tile holds more than two batches
    ref, _ = reference(host, cam, 1)
    assert_images_close(out, ref, atol=5e-5)
    if wall:  # the wall saturates the centre: compositing stops early (T >= 1e-4), past the first batch
        centre = ref["alpha"][4:12, 4:12]
        assert centre.min() > 0.999 and centre.max() <= 0.9999 and np.mean(centre > 0.9998) > 0.25
    dtype = {"rgb": wp.vec3, "alpha": wp.float32, "depth": wp.float32}
    tape.backward(
        grads={getattr(out, k): wp.array(weights[k].astype(np.float32), dtype=dtype[k], device=device) for k in weights}
    )
    grads = {
        "means": arrays[0].grad.numpy().astype(np.float64),
        "covs": arrays[1].grad.numpy().astype(np.float64),
        "opacities": arrays[2].grad.numpy().astype(np.float64),
        "sh": arrays[3].grad.numpy().astype(np.float64),
    }
    _check_gradients(host, grads, cam, 1, weights, rng, directions=2, entries=3)


def test_gradients_with_clamped_alpha_and_early_stop(device):
    n = 6
    rng = np.random.default_rng(6)
    lateral = rng.uniform(-0.2, 0.2, (n, 2))
    lateral[::2] = 0.0  # on the optical axis, which hits a pixel centre of the odd-sized image: α clamps
    host = {
        "means": np.concatenate([lateral, np.linspace(-1.0, 1.0, n)[:, None]], axis=1),
        "covs": np.repeat((np.eye(3) * 0.35**2)[None], n, axis=0) + np.diag([0.01, -0.005, 0.0])[None],
        "opacities": np.array([0.9999, 0.99, 0.9995, 0.98, 0.9999, 0.97]),
        "sh": rng.normal(size=(n, 4, 3)) * 0.3,
    }
    cam = camera(25, 21, eye=(0.0, 0.0, -4.0))
    weights = {
        "rgb": rng.normal(size=(21, 25, 3)),
        "alpha": rng.normal(size=(21, 25)),
        "depth": rng.normal(size=(21, 25)),
    }
    _, decisions = reference(host, cam, 1)
    assert decisions.alpha_clamped.any() and (decisions.included.sum(axis=1) < n).any()
    arrays = device_inputs(host, device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=1, background=BACKGROUND)
    tape.backward(
        grads={
            out.rgb: wp.array(weights["rgb"].astype(np.float32), dtype=wp.vec3, device=device),
            out.alpha: wp.array(weights["alpha"].astype(np.float32), device=device),
            out.depth: wp.array(weights["depth"].astype(np.float32), device=device),
        }
    )
    grads = {
        "means": arrays[0].grad.numpy(),
        "covs": arrays[1].grad.numpy(),
        "opacities": arrays[2].grad.numpy(),
        "sh": arrays[3].grad.numpy(),
    }
    _check_gradients(host, {k: v.astype(np.float64) for k, v in grads.items()}, cam, 1, weights, rng, rtol=3e-4)


@wp.kernel
def weighted_sum_kernel(rgb: wp.array2d[wp.vec3], weights: wp.array2d[wp.vec3], loss: wp.array[float]):
    i, j = wp.tid()
    wp.atomic_add(loss, 0, wp.dot(rgb[i, j], weights[i, j]))


def test_scalar_loss_from_taped_kernel(device):
    """tape.backward(loss) through a further Warp kernel equals tape.backward(grads=...)."""
    rng = np.random.default_rng(7)
    host = host_inputs(random_splats(rng, 25, degree=2))
    cam = camera(30, 22)
    weights = rng.normal(size=(22, 30, 3)).astype(np.float32)
    weights_wp = wp.array(weights, dtype=wp.vec3, device=device)
    results = []
    for use_loss_kernel in (True, False):
        arrays = device_inputs(host, device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = rasterize(*arrays, cam, sh_degree=2)
            if use_loss_kernel:
                loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
                wp.launch(
                    weighted_sum_kernel, dim=(22, 30), inputs=[out.rgb, weights_wp], outputs=[loss], device=device
                )
        if use_loss_kernel:
            tape.backward(loss)
            np.testing.assert_allclose(loss.numpy()[0], (out.numpy().rgb * weights).sum(), rtol=1e-4)
        else:
            tape.backward(grads={out.rgb: weights_wp})
        results.append([a.grad.numpy() for a in arrays])
    for with_kernel, direct in zip(*results):
        np.testing.assert_allclose(with_kernel, direct, rtol=1e-4, atol=1e-6 * np.abs(direct).max())


# ---------------------------------------------------------------- gradients of the float32 forward itself
# The tests above differentiate the float64 reference with its discrete decisions frozen. These take central
# differences of the Warp forward itself, nothing frozen. A pixel-sampled image is piecewise smooth in the
# inputs: it jumps where a pixel's α crosses the 1/255 cut (or the T < 1e-4 early stop). The true derivative
# almost everywhere is the frozen one, but a central difference whose ±h straddles a jump picks up
# jump / (2h) on top. So each step is checked to cross no decision (float64 reference, non-frozen) before
# the comparison is made.
def _smooth_targets(height: int, width: int) -> dict:
    """Low-frequency target images (not renders, not binary) for a smooth loss."""
    y, x = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij")
    rgb = np.stack(
        [0.5 + 0.3 * np.sin(2 * np.pi * x + c) * np.cos(np.pi * y + 2 * c) for c in (0.0, 1.0, 2.0)], axis=-1
    )
    alpha = 0.4 + 0.3 * np.cos(2 * np.pi * (x - 0.3)) * np.sin(np.pi * y + 0.5)
    return {"rgb": rgb, "alpha": alpha, "depth": 4.0 * alpha}


def _smooth_loss(img, targets) -> tuple[float, dict]:
    """L = mean_p(½‖rgb − t‖² + (alpha − t)² + 0.05 (depth − t)²) in float64, and ∂L/∂(rgb, alpha, depth)."""
    count = img.alpha.size
    d_rgb = img.rgb.astype(np.float64) - targets["rgb"]
    d_alpha = img.alpha.astype(np.float64) - targets["alpha"]
    d_depth = img.depth.astype(np.float64) - targets["depth"]
    loss = (0.5 * (d_rgb**2).sum() + (d_alpha**2).sum() + 0.05 * (d_depth**2).sum()) / count
    return loss, {"rgb": d_rgb / count, "alpha": 2.0 * d_alpha / count, "depth": 0.1 * d_depth / count}


def _same_decisions(a, b) -> bool:
    return (
        np.array_equal(a.visible, b.visible)
        and np.array_equal(a.order, b.order)
        and np.array_equal(a.included, b.included)
        and np.array_equal(a.alpha_clamped, b.alpha_clamped)
        and np.array_equal(a.color_clamped, b.color_clamped)
    )


def _smooth_scene() -> dict:
    """Four overlapping splats well inside the image (opacity 0.62–0.82, so no α clamp and T stays > 1e-3),
    plus a wide one centred outside the 1.3× FOV limit whose tail covers the right of the image (its
    Jacobian is clamped)."""
    rng = np.random.default_rng(21)
    host = host_inputs(random_splats(rng, 4, degree=1, spread=0.45, scale=(0.12, 0.25), logit=(0.5, 1.5)))
    scene = {
        "means": np.concatenate([host["means"], [[3.6, 0.3, 0.5]]]),
        "covs": np.concatenate([host["covs"], (np.eye(3) * 0.9**2 + np.diag([0.0, 0.1, -0.2]))[None]]),
        "opacities": np.concatenate([host["opacities"], [0.8]]),
        "sh": np.concatenate([host["sh"], rng.normal(size=(1, 4, 3)) * 0.2]),
    }
    return {key: value.astype(np.float32).astype(np.float64) for key, value in scene.items()}


def test_gradients_match_finite_differences_of_the_forward(device):
    """∂L/∂(means, covariances, opacities, SH) from the tape equal central differences of the float32 Warp
    forward, entry by entry and along random directions."""
    host = _smooth_scene()
    cam = camera(40, 32)
    degree = 1
    targets = _smooth_targets(cam.height, cam.width)
    proj = project_ref(host["means"], host["covs"], cam)
    cam_x = host["means"] @ cam.rotation.T + cam.translation
    assert cam_x[4, 0] / cam_x[4, 2] > 0.65 * cam.width / cam.fx and proj["mean2d"][4, 0] > cam.width  # clamped
    assert min_threshold_margin(host["means"], host["covs"], host["opacities"], cam) > 1e-3

    arrays = device_inputs(host, device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=degree, background=BACKGROUND)
    assert (out.tile_counts.numpy() > 0).all()
    _, adjoints = _smooth_loss(out.numpy(), targets)
    dtype = {"rgb": wp.vec3, "alpha": wp.float32, "depth": wp.float32}
    tape.backward(
        grads={
            getattr(out, key): wp.array(adjoints[key].astype(np.float32), dtype=dtype[key], device=device)
            for key in adjoints
        }
    )
    grads = dict(zip(("means", "covs", "opacities", "sh"), (a.grad.numpy().astype(np.float64) for a in arrays)))
    _, decisions = reference(host, cam, degree)
    assert 1.0 - out.numpy().alpha.max() > 1e-3 and not decisions.alpha_clamped.any()

    rasterizer = Rasterizer()

    def loss_at(values: dict) -> float:
        image = rasterizer(*device_inputs(values, device), cam, sh_degree=degree, background=BACKGROUND)
        return _smooth_loss(image.numpy(), targets)[0]

    rng = np.random.default_rng(22)
    steps = {"means": 3e-4, "covs": 3e-5, "opacities": 3e-4, "sh": 1e-3}
    for name, step in steps.items():
        value, grad = host[name], grads[name].reshape(host[name].shape)
        assert np.abs(grad).max() > 0.0
        probes = [np.eye(value.size)[flat].reshape(value.shape) for flat in range(value.size)]
        probes += [unit / np.linalg.norm(unit) for unit in rng.normal(size=(3,) + value.shape)]
        for probe in probes:
            # the values the device really sees, so the step is exact
            plus = dict(host, **{name: (value + step * probe).astype(np.float32).astype(np.float64)})
            minus = dict(host, **{name: (value - step * probe).astype(np.float32).astype(np.float64)})
            for moved in (plus, minus):  # no pixel crosses the α cut between the two sides
                assert _same_decisions(reference(moved, cam, degree)[1], decisions), (name, "step crosses a cut")
            fd = (loss_at(plus) - loss_at(minus)) / (2.0 * step)
            analytic = float((grad * (plus[name] - minus[name])).sum()) / (2.0 * step)
            # a 10 % error in any sizeable entry fails; the absolute term is float32 noise on tiny entries
            scale = np.abs(grad).max() * np.abs(probe).max()
            assert abs(analytic - fd) <= 1e-2 * abs(fd) + 2e-3 * scale, (name, np.abs(probe).argmax(), analytic, fd)


def test_silhouette_gradient_of_one_splat_matches_forward_differences(device):
    """One splat, binary target, silhouette loss taped through ``losses.silhouette_loss_kernel``: the gradient
    w.r.t. the mean equals central differences of the Warp forward with steps that cross no α cut. (A step of
    1e-3 here moves one pixel across α = 1/255 and its central difference is off by ~20 %: that is the jump,
    not a gradient error.)"""
    from warpcage.kernels import losses

    cam = Camera.look_at([0.0, 0.0, -4.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 40, 40, 45.0)
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(1, 3)) * 0.1
    factor = rng.normal(size=(1, 3, 3)) * 0.15
    host = {
        "means": mean,
        "covs": (factor @ factor.transpose(0, 2, 1) + 1e-4 * np.eye(3)).astype(np.float32).astype(np.float64),
        "opacities": np.array([0.9]),
        "sh": np.full((1, 1, 3), 0.5),
    }
    target = (rng.random((40, 40)) > 0.5).astype(np.float32)
    target_wp = wp.array(target, device=device)
    arrays = device_inputs(host, device, requires_grad=True)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=0)
        launch_per_pixel(losses.silhouette_loss_kernel, inputs=[out.alpha, target_wp, 1.0], outputs=[loss])
    tape.backward(loss)
    grad = arrays[0].grad.numpy()[0].astype(np.float64)
    _, decisions = reference(host, cam, 0)
    rasterizer = Rasterizer()
    step = 2e-4
    for axis in range(3):
        fds = []
        for sign in (1.0, -1.0):
            moved = dict(host, means=host["means"] + sign * step * np.eye(3)[axis])
            assert _same_decisions(reference(moved, cam, 0)[1], decisions)
            alpha = rasterizer(*device_inputs(moved, device), cam, sh_degree=0).alpha.numpy().astype(np.float64)
            fds.append(((alpha - target) ** 2).mean())
        fd = (fds[0] - fds[1]) / (2.0 * step)
        assert abs(grad[axis] - fd) <= 1e-2 * abs(fd) + 1e-3 * np.abs(grad).max(), (axis, grad[axis], fd)


# ---------------------------------------------------------------- invariance
def test_rigid_motion_of_scene_and_camera_leaves_image_unchanged(device):
    rng = np.random.default_rng(8)
    host = host_inputs(random_splats(rng, 60, degree=0))
    cam = camera(36, 28)
    axis_angle = rng.normal(size=4)
    rot = quat_wxyz_to_matrix((axis_angle / np.linalg.norm(axis_angle))[None])[0]
    shift = np.array([0.7, -1.2, 2.5])
    moved = dict(host, means=host["means"] @ rot.T + shift, covs=np.einsum("ij,njk,lk->nil", rot, host["covs"], rot))
    motion = np.eye(4)
    motion[:3, :3] = rot
    motion[:3, 3] = shift
    moved_cam = Camera(
        cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.world_to_camera @ np.linalg.inv(motion)
    )
    a = rasterize(*device_inputs(host, device), cam, sh_degree=0, background=BACKGROUND).numpy()
    b = rasterize(*device_inputs(moved, device), moved_cam, sh_degree=0, background=BACKGROUND).numpy()
    assert a.alpha.max() > 0.5
    np.testing.assert_allclose(b.rgb, a.rgb, atol=2e-4)
    np.testing.assert_allclose(b.alpha, a.alpha, atol=2e-4)
    np.testing.assert_allclose(b.depth, a.depth, atol=2e-4 * a.depth.max())


# ---------------------------------------------------------------- the reusable plan
def test_rasterizer_grows_and_reuses_buffers(device):
    rng = np.random.default_rng(9)
    host = host_inputs(random_splats(rng, 50))
    cam = camera(40, 32)
    arrays = device_inputs(host, device)
    plan = Rasterizer(capacity=1)
    first = plan(*arrays, cam, sh_degree=3).numpy()
    assert plan.capacity >= 50
    grown = plan.capacity
    again = plan(*arrays, cam, sh_degree=3)
    assert plan.capacity == grown
    np.testing.assert_array_equal(again.numpy().rgb, first.rgb)
    ref, _ = reference(host, cam, 3, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(first.rgb, ref["rgb"], atol=2e-5)


def test_a_reused_rasterizer_renders_like_a_fresh_one(device):
    """One Rasterizer renders and differentiates a sequence of scenes, pair counts, splat counts, image sizes,
    backgrounds and modes (reusing and reallocating its buffers) exactly as a new Rasterizer renders each of them."""
    rng = np.random.default_rng(21)
    scenes = [host_inputs(random_splats(rng, n)) for n in (40, 40, 65)]
    cases = [  # (scene, camera, background, alpha_only)
        (0, camera(40, 32), BACKGROUND, False),
        (1, camera(40, 32, eye=(0.5, -0.3, -3.5)), (0.0, 0.0, 0.0), False),  # same N, other pair count
        (1, camera(40, 32, eye=(0.5, -0.3, -3.5)), (0.0, 0.0, 0.0), True),
        (2, camera(24, 40), BACKGROUND, False),  # other N and image size: buffers reallocated
        (0, camera(40, 32), BACKGROUND, False),
    ]
    reused = Rasterizer(capacity=8)  # the pair buffers grow, and the pairs are emitted again

    def render_and_differentiate(plan, index, cam, background, alpha_only):
        arrays = device_inputs(scenes[index], device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = plan(*arrays, cam, sh_degree=3, background=background, alpha_only=alpha_only)
        alpha = out.alpha.numpy().copy()
        rgb = None if alpha_only else out.rgb.numpy().copy()
        image = (cam.height, cam.width)
        seeds = {out.alpha: wp.ones(image, dtype=float, device=device)}
        if not alpha_only:
            seeds[out.rgb] = wp.full(image, wp.vec3(0.5, -1.0, 2.0), dtype=wp.vec3, device=device)
            seeds[out.depth] = wp.full(image, 0.25, dtype=float, device=device)
        tape.backward(grads=seeds)
        return alpha, rgb, [a.grad.numpy().copy() for a in arrays]

    for index, cam, background, alpha_only in cases:
        got = render_and_differentiate(reused, index, cam, background, alpha_only)
        expected = render_and_differentiate(Rasterizer(), index, cam, background, alpha_only)
        np.testing.assert_array_equal(got[0], expected[0])
        if not alpha_only:
            np.testing.assert_array_equal(got[1], expected[1])
        # the CPU adds in a fixed order; CUDA's compositing atomics in any order
        tolerance = 1e-6 if wp.get_device(device).is_cuda else 0.0
        for mine, theirs in zip(got[2], expected[2]):
            np.testing.assert_allclose(mine, theirs, rtol=0.0, atol=tolerance * max(np.abs(theirs).max(), 1e-30))


@pytest.mark.parametrize("capacity", [10_000, 300])
def test_emitted_pairs_are_each_splats_tiles_in_depth_order(device, capacity):
    """emit_tile_keys_kernel writes, for the k-th splat in depth order, its tiles row-major at [end(k−1), end(k)):
    splats with no tile, one, and more than a warp's 32; n not a multiple of 32 (the CUDA warps share the slots
    of their 32 splats); slots past ``capacity`` dropped with the overflow flag raised."""
    rng = np.random.default_rng(28)
    n, tiles_x = 75, 20
    x0 = rng.integers(0, 15, n)
    y0 = rng.integers(0, 15, n)
    width = rng.choice([0, 1, 1, 2, 3, 8], n)
    height = rng.choice([1, 1, 2, 5, 6], n)
    rects = np.stack([x0, y0, x0 + width, y0 + height], axis=1).astype(np.int32)
    order = rng.permutation(n).astype(np.int32)
    counts = (width * height)[order]
    ends = np.cumsum(counts).astype(np.int32)
    assert counts.max() > 32 and (counts == 0).any()
    slots = 2 * capacity
    keys = wp.full(slots, -1, dtype=wp.int32, device=device)
    ids = wp.full(slots, -1, dtype=wp.int32, device=device)
    overflow = wp.zeros(1, dtype=wp.int32, device=device)
    wp.launch(
        raster_kernels.emit_tile_keys_kernel,
        dim=whole_warps(n),
        inputs=[
            wp.array(order, dtype=wp.int32, device=device),
            wp.array(rects, dtype=wp.vec4i, device=device),
            wp.array(ends, dtype=wp.int32, device=device),
            n,
            tiles_x,
            capacity,
        ],
        outputs=[keys, ids, overflow],
        device=device,
    )
    expected_keys, expected_ids = [], []
    for i in order:
        x_0, y_0, x_1, y_1 = rects[i]
        for y in range(y_0, y_1):
            for x in range(x_0, x_1):
                expected_keys.append(y * tiles_x + x)
                expected_ids.append(i)
    written = min(capacity, len(expected_keys))
    np.testing.assert_array_equal(keys.numpy()[:written], expected_keys[:written])
    np.testing.assert_array_equal(ids.numpy()[:written], expected_ids[:written])
    assert (keys.numpy()[written:] == -1).all() and (ids.numpy()[written:] == -1).all()
    assert overflow.numpy()[0] == int(len(expected_keys) > capacity)


def test_sync_free_mode_reports_overflow_and_recovers(device):
    rng = np.random.default_rng(11)
    host = host_inputs(random_splats(rng, 50))
    cam = camera(40, 32)
    arrays = device_inputs(host, device)
    plan = Rasterizer(capacity=8, sync_free=True)
    out = plan(*arrays, cam, sh_degree=3, background=BACKGROUND)
    assert out.num_intersections is None
    assert plan.overflowed()
    for _ in range(20):
        out = plan(*arrays, cam, sh_degree=3, background=BACKGROUND)
        if not plan.overflowed():
            break
    assert not plan.overflowed()
    ref, _ = reference(host, cam, 3)
    assert_images_close(out, ref)
    # gradients of the sync-free path equal those of the default path
    grads = []
    for render_fn in (plan, rasterize):
        arrays = device_inputs(host, device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = render_fn(*arrays, cam, sh_degree=3, background=BACKGROUND)
        tape.backward(
            grads={
                out.alpha: wp.ones((32, 40), dtype=float, device=device),
                out.rgb: wp.ones((32, 40), dtype=wp.vec3, device=device),
            }
        )
        grads.append([a.grad.numpy() for a in arrays])
    for sync_free_grad, default_grad in zip(*grads):
        assert np.abs(default_grad).max() > 0.0
        np.testing.assert_allclose(sync_free_grad, default_grad, rtol=1e-5, atol=1e-6 * np.abs(default_grad).max())


def test_reusing_a_rasterizer_before_backward_raises(device):
    rng = np.random.default_rng(12)
    host = host_inputs(random_splats(rng, 10, degree=0))
    arrays = device_inputs(host, device, requires_grad=True)
    plan = Rasterizer()
    tape = wp.Tape()
    with tape:
        out = plan(*arrays, camera(16, 16), sh_degree=0)
        plan(*arrays, camera(16, 16, eye=(1.0, 0.0, -4.0)), sh_degree=0)
    with pytest.raises(WarpcageError, match="called again"):
        tape.backward(grads={out.rgb: wp.ones((16, 16), dtype=wp.vec3, device=device)})


def test_alpha_only_render_has_the_same_coverage_and_coverage_gradients(device):
    rng = np.random.default_rng(21)
    host = host_inputs(random_splats(rng, 80))
    cam = camera(40, 32)
    results = []
    for alpha_only in (False, True):
        arrays = device_inputs(host, device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = rasterize(*arrays, cam, sh_degree=3, background=BACKGROUND, alpha_only=alpha_only)
        weights = np.linspace(0.5, 1.5, 32 * 40, dtype=np.float32).reshape(32, 40)
        tape.backward(grads={out.alpha: wp.array(weights, dtype=float, device=device)})
        results.append((out.alpha.numpy().copy(), [a.grad.numpy().copy() for a in arrays[:3]], out))
    (alpha, grads, full), (alpha_a, grads_a, coverage) = results
    np.testing.assert_array_equal(alpha_a, alpha)
    for g, g_a in zip(grads, grads_a):
        assert np.abs(g).max() > 0.0
        np.testing.assert_allclose(g_a, g, rtol=1e-6, atol=1e-7 * np.abs(g).max())
    assert full.rgb is not None and coverage.rgb is None and coverage.depth is None
    with pytest.raises(WarpcageError, match="alpha_only"):
        coverage.numpy()


def test_blending_weights_add_up_to_the_coverage(device):
    """Σ_i Σ_p α_i T_i = Σ_p (1 − T_final): the weights of all splats make exactly the rendered alpha."""
    rng = np.random.default_rng(22)
    host = host_inputs(random_splats(rng, 120))
    plan = Rasterizer()
    out = plan(*device_inputs(host, device), camera(40, 32), sh_degree=3)
    weights = plan.blending_weights().numpy()
    assert weights.shape == (120,) and weights.min() >= 0.0
    assert weights.sum() == pytest.approx(float(out.alpha.numpy().astype(np.float64).sum()), rel=1e-4)
    culled = out.tile_counts.numpy() == 0
    assert np.all(weights[culled] == 0.0)
    plan(*device_inputs(host, device), camera(40, 32), sh_degree=3, alpha_only=True)
    with pytest.raises(WarpcageError, match="blending_weights"):
        plan.blending_weights()


def test_one_shot_rasterize_reuses_buffers_only_when_free(device):
    from warpcage import rendering

    rendering.clear_rasterize_cache()
    rng = np.random.default_rng(23)
    host = host_inputs(random_splats(rng, 40))
    cam_a, cam_b = camera(40, 32), camera(40, 32, eye=(1.0, 0.0, -4.0))
    arrays = device_inputs(host, device)
    first = rasterize(*arrays, cam_a, sh_degree=3)
    kept = first.alpha.numpy().copy()
    second = rasterize(*arrays, cam_b, sh_degree=3)  # the first result is alive: other buffers
    np.testing.assert_array_equal(first.alpha.numpy(), kept)
    assert not np.array_equal(second.alpha.numpy(), kept)
    key = (str(wp.get_device(device)), 40, 32)
    assert len(rendering._rasterize_cache[key]) == 2
    del first, second
    for _ in range(3):
        np.testing.assert_array_equal(rasterize(*arrays, cam_a, sh_degree=3).alpha.numpy(), kept)
    assert len(rendering._rasterize_cache[key]) == 2  # freed buffers are reused, none added
    alive = [rasterize(*arrays, cam_a, sh_degree=3) for _ in range(rendering.RASTERIZE_CACHE_DEPTH + 2)]
    assert len(rendering._rasterize_cache[key]) == rendering.RASTERIZE_CACHE_DEPTH  # bounded, however many live
    np.testing.assert_array_equal(alive[-1].alpha.numpy(), kept)
    del alive
    rendering.clear_rasterize_cache()
    assert not rendering._rasterize_cache


def test_host_images_do_not_change_when_the_rasterizer_renders_again(device):
    rng = np.random.default_rng(24)
    arrays = device_inputs(host_inputs(random_splats(rng, 30)), device)
    plan = Rasterizer()
    image = plan(*arrays, camera(16, 16), sh_degree=3).numpy()
    kept = image.alpha.copy(), image.rgb.copy()
    plan(*arrays, camera(16, 16, eye=(1.0, 0.0, -4.0)), sh_degree=3)
    np.testing.assert_array_equal(image.alpha, kept[0])
    np.testing.assert_array_equal(image.rgb, kept[1])


# ---------------------------------------------------------------- validation and host helpers
def test_projected_fields_are_columns_of_one_record_and_their_gradients_of_its_gradient():
    """The Rasterizer keeps each projected splat in one record (the compositing kernels' layout) and clears all their
    gradients in one memset: each field is a strided view of its columns, with ``.grad`` the same columns of the
    gradient records; fields 0-9 in the order of the compositing backward's gradient record. The images are views
    of one block likewise (alpha, rgb, depth)."""
    from warpcage.kernels import projection, raster
    from warpcage.rendering import _RECORD_COLUMNS, _image_block, _projected_records

    cpu = wp.get_device("cpu")
    floats = int(projection.SPLAT_RECORD_FLOATS)
    records, views = _projected_records(4, cpu)
    assert records.shape == (4, floats) and records.grad.shape == (4, floats)
    values = np.arange(4 * floats, dtype=np.float32).reshape(4, floats)
    records.assign(values)
    records.grad.assign(-values)
    columns = []
    for name, (first, stop, dtype) in _RECORD_COLUMNS.items():
        view = views[name]
        assert view.dtype == dtype and view.shape == (4,)
        np.testing.assert_array_equal(view.numpy().reshape(4, -1), values[:, first:stop])
        np.testing.assert_array_equal(view.grad.numpy().reshape(4, -1), -values[:, first:stop])
        columns += range(first, stop)
    assert columns == list(range(int(raster.SPLAT_GRADIENT_FIELDS)))
    records.grad.zero_()
    assert all(not v.grad.numpy().any() for v in views.values())
    empty_records, empty = _projected_records(0, cpu)
    assert empty_records.shape == (0, floats)
    assert all(v.shape == (0,) and v.requires_grad for v in empty.values())

    block, alpha, rgb, depth = _image_block(3, 2, cpu)
    block.grad.assign(np.arange(30, dtype=np.float32))
    np.testing.assert_array_equal(alpha.grad.numpy(), np.arange(6).reshape(2, 3))
    np.testing.assert_array_equal(rgb.grad.numpy(), np.arange(6, 24).reshape(2, 3, 3))
    np.testing.assert_array_equal(depth.grad.numpy(), np.arange(24, 30).reshape(2, 3))


def test_tape_zero_clears_every_gradient_and_a_second_backward_repeats_the_first(device):
    """The backward is one function on the tape, which zeroes the inputs', the records' and the images' gradients
    (one array each): after ``tape.zero()`` a second backward gives the same gradients, and the tape zeroes at most
    six arrays (four inputs, records, images)."""
    rng = np.random.default_rng(26)
    arrays = device_inputs(host_inputs(random_splats(rng, 30)), device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = Rasterizer()(*arrays, camera(24, 20), sh_degree=3, background=BACKGROUND)
    seeds = {out.rgb: wp.ones((20, 24), dtype=wp.vec3, device=device), out.depth: wp.ones((20, 24), device=device)}
    tape.backward(grads=seeds)
    first = [a.grad.numpy().copy() for a in arrays]
    assert all(np.abs(g).max() > 0.0 for g in first)
    assert len(tape.gradients) <= 6
    tape.zero()
    assert all(not g.numpy().any() for g in tape.gradients.values())
    assert not out.rgb.grad.numpy().any() and not out.means2d.grad.numpy().any()
    tape.backward(grads=seeds)
    for g, again in zip(first, (a.grad.numpy() for a in arrays)):
        np.testing.assert_allclose(again, g, rtol=1e-6, atol=1e-7 * np.abs(g).max())


def test_a_live_tape_keeps_its_render_from_being_reused(device):
    """rasterize() reuses cached buffers only when nothing holds their last call: a tape with that call's backward
    counts, even with the DeviceRender gone, so its backward still runs after further one-shot renders."""
    from warpcage import rendering

    rendering.clear_rasterize_cache()
    rng = np.random.default_rng(27)
    host = host_inputs(random_splats(rng, 30))
    arrays = device_inputs(host, device, requires_grad=True)
    cam = camera(24, 20)
    tape = wp.Tape()
    with tape:
        out = rasterize(*arrays, cam, sh_degree=3)
    seed = wp.ones((20, 24), dtype=wp.vec3, device=device)
    rgb_grad = out.rgb.grad
    del out
    rasterize(*device_inputs(host, device), camera(24, 20, eye=(1.0, 0.0, -4.0)), sh_degree=3)
    assert len(rendering._rasterize_cache[(str(wp.get_device(device)), 24, 20)]) == 2
    rgb_grad.assign(seed)
    tape.backward()  # the one-shot render above used other buffers: no "called again"
    assert np.abs(arrays[0].grad.numpy()).max() > 0.0
    del tape
    rendering.clear_rasterize_cache()


def test_bad_inputs_raise_clear_errors():
    host = host_inputs(random_splats(np.random.default_rng(13), 4, degree=1))
    means, covs, opac, sh = device_inputs(host, "cpu")
    cam = camera(16, 16)
    with pytest.raises(SplatDataError, match="sh_degree"):
        rasterize(means, covs, opac, sh, cam, sh_degree=4)
    with pytest.raises(SplatDataError, match="needs 9"):
        rasterize(means, covs, opac, sh, cam, sh_degree=2)
    with pytest.raises(SplatDataError, match="opacities has 3 rows"):
        rasterize(means, covs, opac[:3], sh, cam, sh_degree=1)
    with pytest.raises(SplatDataError, match="means must be"):
        rasterize(wp.zeros(4, dtype=wp.vec4), covs, opac, sh, cam, sh_degree=1)
    with pytest.raises(WarpcageError, match="background"):
        rasterize(means, covs, opac, sh, cam, sh_degree=1, background=(0.0, np.nan, 0.0))
    with pytest.raises(WarpcageError, match="camera"):
        rasterize(means, covs, opac, sh, "camera.json", sh_degree=1)


def test_render_and_png_helpers(tmp_path):
    splats = random_splats(np.random.default_rng(14), 40, degree=1)
    cam = camera(30, 20)
    img = render(splats, cam, device="cpu", background=(1.0, 1.0, 1.0))
    assert img.rgb.shape == (20, 30, 3) and img.alpha.shape == (20, 30) and img.depth.shape == (20, 30)
    write_png(img.rgb, tmp_path / "rgb.png")
    unit = depth_to_unit(img.depth, img.alpha)
    covered = img.alpha >= 0.05
    assert unit[~covered].max(initial=0.0) == 0.0
    assert np.isclose(unit[covered].max(), 1.0) and np.isclose(unit[covered].min(), 0.1)
    write_png(unit, tmp_path / "depth.png", bit_depth=16)
    with Image.open(tmp_path / "rgb.png") as picture:
        assert picture.size == (30, 20) and picture.mode == "RGB"
        np.testing.assert_allclose(np.asarray(picture) / 255.0, np.clip(img.rgb, 0, 1), atol=0.5 / 255 + 1e-6)
    with Image.open(tmp_path / "depth.png") as picture:
        assert picture.size == (30, 20)
        np.testing.assert_allclose(np.asarray(picture) / 65535.0, unit, atol=0.5 / 65535 + 1e-6)
    with pytest.raises(WarpcageError):
        write_png(np.zeros((4, 4, 3)), tmp_path / "bad.png", bit_depth=16)
