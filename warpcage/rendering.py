"""Differentiable tile-based rasterization of 3D Gaussian splats (3DGS / gsplat conventions) on Warp.

Stages, each a kernel in ``warpcage.kernels``:

1. ``projection.project_gaussians_kernel``: EWA projection, culling and tile footprint, into one record per splat
   (``projection.SPLAT_RECORD_FLOATS`` floats: mean, conic, opacity, colour, depth).
2. Binning: a radix sort of the splats by depth and the prefix sum of their tile counts in that order; then
   ``sh.evaluate_sh_colors_kernel`` (view-dependent colour from SH, into the records) and one (tile, splat) pair
   per touched tile are queued before the pair count is read back (the one sync of a call); then a radix sort of
   the pairs by tile index only (stable, so each tile's pairs stay in depth order; a few bits a pair instead of
   tile + 32 depth bits), tile ranges and, on the CPU, a gather of the projected splats into sorted order.
3. ``raster.composite_tiles_forward_kernel``: per-pixel front-to-back compositing, reading each tile's splats
   in batches (on CUDA staged through shared memory, one splat per thread of the tile's block).
4. Backward, one function on the active ``wp.Tape`` (``Tape.record_func``): ``raster.composite_tiles_backward_kernel``
   adds into the gradient records (the records' layout: one memset clears them), then
   ``sh.evaluate_sh_colors_backward_kernel`` and Warp's generated adjoint of stage 1 take them to the inputs.

Inside ``with wp.Tape() as tape:``, ``tape.backward(grads={out.rgb: ..., out.alpha: ..., out.depth: ...})`` (or
the backward of any further taped Warp kernels that read the outputs) accumulates into ``.grad`` of the means,
covariances, opacities and SH arrays that have ``requires_grad``. As with every Warp array, gradients
accumulate: zero them between iterations (``tape.zero()``).

The images are piecewise smooth in the inputs: a pixel jumps by ~T/255 where a splat's α there crosses the
1/255 cut (and by less at the T < 1e-4 early stop). The gradients are the exact derivative between those
jumps (which is the true derivative almost everywhere). A central finite difference whose ±h straddles a
jump adds jump/(2h) on top, so check gradients with steps that cross no cut: for one 10-pixel splat at
40×40, h = 1e-3 world units (0.012 px) already moves a pixel across it and reads 15–20 % off.

Memory is O(N + intersections + pixels). With ``sync_free=False`` (the default) each call reads one int32
(the intersection count) back to the host, like gsplat does; ``sync_free=True`` never syncs and sorts a
fixed-capacity buffer instead (check :meth:`Rasterizer.overflowed` from time to time).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import sys
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import warp as wp

from warpcage.kernels import projection as projection_kernels
from warpcage.kernels import raster as raster_kernels
from warpcage.kernels import sh as sh_kernels

from .camera import Camera
from .errors import CameraError, SplatDataError, WarpcageError
from .parallel import split_launch, split_sums, sum_chunks, whole_warps
from .splats import GaussianSplats
from .tape import active_tape
from .types import Devicelike

__all__ = [
    "DeviceRender",
    "Rasterizer",
    "RenderedImage",
    "clear_rasterize_cache",
    "rasterize",
    "render",
]

#: Splats closer to the camera than this (camera-space z) are culled.
NEAR_PLANE = 0.01
#: Splats farther than this are culled.
FAR_PLANE = 1.0e10
#: Image tiles are TILE_SIZE × TILE_SIZE pixels (the kernels' constant).
TILE_SIZE = int(projection_kernels.TILE_SIZE)
_PIXELS_PER_TILE = TILE_SIZE * TILE_SIZE
#: Fewest tiles a CPU compositing launch is cut into pieces of; pieces per host thread (tiles differ in cost).
_MIN_TILES_PER_PIECE, _PIECES_PER_THREAD = 8, 4


@dataclasses.dataclass(frozen=True)
class RenderedImage:
    """A rendered image on the host.

    Attributes:
        rgb: Composited colour plus T_final·background, shape (H, W, 3), float32 (not clamped).
        alpha: Coverage 1 − T_final in [0, 1], shape (H, W), float32.
        depth: Alpha-weighted camera-space depth Σ α_i T_i z_i (not divided by alpha), shape (H, W), float32;
            None when it was not copied (``DeviceRender.numpy(depth=False)``).
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray | None = None


@dataclasses.dataclass(eq=False)
class DeviceRender:
    """Device outputs of :func:`rasterize` (views of the owning :class:`Rasterizer`'s buffers).

    ``means2d``, ``conics``, ``depths`` and ``colors`` are strided views of one record per splat. A loss may read them
    on the tape; after ``tape.backward`` their ``.grad`` are zero (the projection's adjoint consumes them, as Warp's
    adjoint of any output it wrote does): read the gradients of the inputs.

    Attributes:
        rgb: Colour, shape (H, W), vec3; None for an ``alpha_only`` render.
        alpha: 1 − T_final, shape (H, W), float32.
        depth: Alpha-weighted camera-space z (not normalised by alpha), shape (H, W), float32; None for an
            ``alpha_only`` render.
        means2d: Projected centres (u, v) in pixels, shape [N], vec2 (zero for culled splats).
        conics: Inverse 2D covariances (xx, xy, yy), shape [N], vec3 (zero for culled splats).
        depths: Camera-space z of the centres, shape [N], float32 (zero for culled splats).
        colors: View-dependent RGB from SH, shape [N], vec3 (zero after an ``alpha_only`` render).
        tile_counts: Number of 16×16 tiles each splat touches, shape [N], int32 (0 = culled).
        num_intersections: Total (tile, splat) pairs, or None in sync-free mode (not read back).
    """

    rgb: wp.array | None
    alpha: wp.array
    depth: wp.array | None
    means2d: wp.array
    conics: wp.array
    depths: wp.array
    colors: wp.array
    tile_counts: wp.array
    num_intersections: int | None

    def numpy(self, *, depth: bool = True) -> RenderedImage:
        """Copy the images to the host (synchronises): two or three device→host copies, which later renders
        into the same :class:`Rasterizer` leave as they are.

        Args:
            depth: Copy the depth image too (else ``RenderedImage.depth`` is None).

        Raises:
            WarpcageError: for an ``alpha_only`` render (it has no colour image).
        """
        if self.rgb is None or self.depth is None:
            raise WarpcageError("an alpha_only render has no colour or depth image; read .alpha.numpy() instead")
        return RenderedImage(
            # copies: on the CPU .numpy() is a view that the Rasterizer's next call would overwrite
            rgb=self.rgb.numpy().reshape(self.rgb.shape + (3,)).copy(),
            alpha=self.alpha.numpy().copy(),
            depth=self.depth.numpy().copy() if depth else None,
        )


def _camera_struct(camera: Camera) -> projection_kernels.PinholeCamera:
    cam = projection_kernels.PinholeCamera()
    cam.rotation = wp.mat33(*camera.rotation.astype(np.float32).ravel())
    cam.translation = wp.vec3(*camera.translation.astype(np.float32))
    cam.position = wp.vec3(*camera.position.astype(np.float32))
    cam.fx = float(camera.fx)
    cam.fy = float(camera.fy)
    cam.cx = float(camera.cx)
    cam.cy = float(camera.cy)
    cam.width = int(camera.width)
    cam.height = int(camera.height)
    cam.near = NEAR_PLANE
    cam.far = FAR_PLANE
    return cam


def _check_array(name: str, array, dtype, ndim: int) -> None:
    if not isinstance(array, wp.array):
        raise SplatDataError(f"{name} must be a warp array, got {type(array).__name__}")
    if array.dtype != dtype or array.ndim != ndim:
        raise SplatDataError(
            f"{name} must be a {ndim}-D warp array of {wp.types.type_repr(dtype)}, "
            f"got {array.ndim}-D {wp.types.type_repr(array.dtype)}"
        )


def _check_inputs(means, covariances, opacities, sh, camera, sh_degree, background) -> tuple[int, wp.vec3]:
    _check_array("means", means, wp.vec3, 1)
    _check_array("covariances", covariances, wp.mat33, 1)
    _check_array("opacities", opacities, wp.float32, 1)
    _check_array("sh", sh, wp.vec3, 2)
    n = means.shape[0]
    for name, array in (("covariances", covariances), ("opacities", opacities), ("sh", sh)):
        if array.shape[0] != n:
            raise SplatDataError(f"{name} has {array.shape[0]} rows but means has {n}")
        if array.device != means.device:
            raise SplatDataError(f"{name} is on {array.device} but means is on {means.device}")
    if isinstance(sh_degree, bool) or not isinstance(sh_degree, (int, np.integer)) or not 0 <= sh_degree <= 3:
        raise SplatDataError(f"sh_degree must be an integer in 0..3, got {sh_degree!r}")
    if sh.shape[1] < (sh_degree + 1) ** 2:
        raise SplatDataError(
            f"sh has {sh.shape[1]} coefficients per splat but degree {sh_degree} needs {(sh_degree + 1) ** 2}"
        )
    if not isinstance(camera, Camera):
        raise CameraError(f"camera must be a warpcage Camera, got {type(camera).__name__}")
    try:
        bg = np.asarray(background, dtype=np.float64)
    except (TypeError, ValueError):
        raise WarpcageError(f"background must be three numbers, got {background!r}") from None
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise WarpcageError(f"background must be three finite numbers, got {background!r}")
    return n, wp.vec3(*bg.astype(np.float32))


#: Columns [first, stop) of each projected field in a splat's record (``kernels.projection``'s layout), and its type.
_RECORD_COLUMNS: dict[str, tuple[int, int, Any]] = {
    "means2d": (0, 2, wp.vec2),
    "conics": (2, 5, wp.vec3),
    "opacities": (5, 6, wp.float32),
    "colors": (6, 9, wp.vec3),
    "depths": (9, 10, wp.float32),
}


def _projected_records(n: int, device: wp.Device) -> tuple[wp.array, dict[str, wp.array]]:
    """One zeroed record of ``SPLAT_RECORD_FLOATS`` floats per splat, with ``.grad`` (the gradient records, same
    layout), and its fields (:data:`_RECORD_COLUMNS`) as strided views whose ``.grad`` are the matching columns of
    the gradient records; zero-size arrays of those types when ``n`` = 0 (Warp has no empty slices)."""
    records = wp.zeros((n, projection_kernels.SPLAT_RECORD_FLOATS), dtype=wp.float32, device=device, requires_grad=True)
    views = {}
    for name, (first, stop, dtype) in _RECORD_COLUMNS.items():
        if n == 0:
            views[name] = wp.zeros(0, dtype=dtype, device=device, requires_grad=True)
        elif stop - first == 1:
            views[name] = records[:, first]
        else:
            views[name] = records[:, first:stop].view(dtype)
    return records, views


def _image_block(width: int, height: int, device: wp.Device) -> tuple[wp.array, wp.array, wp.array, wp.array]:
    """(block, alpha, rgb, depth): the three images as consecutive views of one zeroed float32 block with ``.grad``
    (alpha first, then rgb, depth; the views' ``.grad`` are the matching stretches of the block's), so that one
    memset clears all their gradients and a tape zeroes them as one array."""
    pixels = width * height
    block = wp.zeros(5 * pixels, dtype=wp.float32, device=device, requires_grad=True)
    alpha = block[:pixels].reshape((height, width))
    rgb = block[pixels : 4 * pixels].reshape((height, width, 3)).view(wp.vec3)
    depth = block[4 * pixels :].reshape((height, width))
    return block, alpha, rgb, depth


class Rasterizer:
    """Owns the buffers of one differentiable render and reuses them across calls.

    A call overwrites the previous call's outputs and internals, so a Rasterizer holds ONE image at a time:
    render several views on one tape with one Rasterizer per view (the backward of a render whose
    Rasterizer has been called again raises :class:`WarpcageError`). Buffers are reallocated only when N,
    the image size or the intersection count outgrow them.

    Args:
        capacity: Initial capacity for (tile, splat) pairs; grows by ``growth`` when exceeded.
        growth: Factor by which the pair buffers grow past the needed size.
        sync_free: If False (default), each call reads the pair count back to the host (one int32, one
            synchronisation), grows the buffers when needed and sorts exactly that many pairs. If True, it never
            synchronises: it sorts ``capacity`` pairs (padding keys fill the rest) and drops pairs past the
            capacity, raising a device flag that :meth:`overflowed` reads; call :meth:`reserve` then (and
            re-render) — this mode is what CUDA graph capture needs.
    """

    def __init__(self, *, capacity: int = 1 << 16, growth: float = 1.5, sync_free: bool = False):
        if capacity < 1:
            raise WarpcageError(f"capacity must be positive, got {capacity}")
        if growth < 1.0:
            raise WarpcageError(f"growth must be >= 1, got {growth}")
        self._capacity = int(capacity)
        self._growth = float(growth)
        self._sync_free = bool(sync_free)
        self._device: wp.Device | None = None
        self._n = -1
        self._image_size: tuple[int, int] | None = None
        self._pair_buffers_size = 0
        self._overflow: wp.array | None = None
        self._camera: Camera | None = None
        self._camera_kernel: Any = None  # the Warp struct of self._camera
        self._last_with_color = False
        self._render_token = object()  # a new one each call; a tape's backward of the call refers to it

    # ---------------------------------------------------------------- capacity
    @property
    def capacity(self) -> int:
        """Number of (tile, splat) pairs the buffers hold."""
        return self._capacity

    def reserve(self, capacity: int) -> None:
        """Make room for at least ``capacity`` (tile, splat) pairs (reallocated at the next call)."""
        self._capacity = max(self._capacity, int(capacity))

    def overflowed(self) -> bool:
        """True if a sync-free call since the last check dropped pairs (synchronises). When it did, the
        capacity is grown to ``growth`` × the last call's pair count, so one re-render gives the correct
        image."""
        if self._overflow is None or not self._sync_free:  # a counted call emits again what it dropped
            return False
        flag = bool(self._overflow.numpy()[0])
        if flag:
            needed = int(self._ordered_offsets[self._n - 1 : self._n].numpy()[0]) if self._n > 0 else 0
            self._capacity = max(self._capacity, int(math.ceil(max(needed, 1) * self._growth)))
            self._overflow.zero_()
        return flag

    # ---------------------------------------------------------------- buffers
    def _allocate(self, n: int, width: int, height: int, device) -> None:
        device = wp.get_device(device)
        if device != self._device:
            self._device = device
            self._n = -1
            self._image_size = None
            self._pair_buffers_size = 0
            self._overflow = wp.zeros(1, dtype=wp.int32, device=device)
        if n != self._n:
            self._n = n
            # the projected splats, one record each (kernels.projection's layout), and their gradient records, which the
            # compositing backward adds into: one memset clears them, a tape zeroes one array
            self._records, views = _projected_records(n, device)
            self._means2d, self._conics = views["means2d"], views["conics"]
            self._opacities, self._colors, self._depths = views["opacities"], views["colors"], views["depths"]
            # the records as the compositing kernels read them, SPLAT_RECORD_VECTORS 16-byte vectors a splat
            self._record_vectors = self._records.reshape((n * projection_kernels.SPLAT_RECORD_VECTORS, 4)).view(wp.vec4)
            self._tile_rects = wp.zeros(n, dtype=wp.vec4i, device=device)
            self._tile_counts = wp.zeros(n, dtype=wp.int32, device=device)
            self._depth_keys = wp.zeros(2 * n, dtype=wp.int32, device=device)  # radix sort needs 2× room
            self._depth_order = wp.zeros(2 * n, dtype=wp.int32, device=device)
            self._ordered_counts = wp.zeros(n, dtype=wp.int32, device=device)
            self._ordered_offsets = wp.zeros(n, dtype=wp.int32, device=device)
        if (width, height) != self._image_size:
            self._image_size = (width, height)
            self._tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
            self._tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
            num_tiles = self._tiles_x * self._tiles_y
            self._tile_ranges = wp.zeros(2 * num_tiles, dtype=wp.int32, device=device)  # cleared in one memset
            self._tile_starts = self._tile_ranges[:num_tiles]
            self._tile_ends = self._tile_ranges[num_tiles:]
            self._images, self._alpha, self._rgb, self._depth = _image_block(width, height, device)
            self._final_transmittance = wp.zeros((height, width), dtype=wp.float32, device=device)
            self._contributor_end = wp.zeros((height, width), dtype=wp.int32, device=device)
        if self._pair_buffers_size < self._capacity:
            self._pair_buffers_size = self._capacity
            self._keys = wp.zeros(2 * self._capacity, dtype=wp.int32, device=device)
            self._splat_ids = wp.zeros(2 * self._capacity, dtype=wp.int32, device=device)
            # the CPU composites from sorted copies of the records; CUDA stages them in shared memory instead
            records = 0 if device.is_cuda else self._capacity
            self._sorted_splats = wp.zeros(records, dtype=raster_kernels.Splat2D, device=device)

    def _outputs_in_use(self) -> bool:
        """True while anything besides this Rasterizer (a DeviceRender, a variable, a tape holding the latest call's
        backward) refers to an output array or the backward of its latest call."""
        if self._image_size is None:
            return False
        names = ("_rgb", "_alpha", "_depth", "_means2d", "_conics", "_depths", "_colors", "_tile_counts")
        # two references are this object's attribute and getrefcount's own argument
        held = ("_render_token", *names)
        return any(sys.getrefcount(getattr(self, name)) > 2 for name in held)

    def _order_by_depth(self, n: int, device) -> None:
        """Sort the splats by depth and prefix-sum their tile counts in that order (``_ordered_offsets``)."""
        if n == 0:
            return
        # the projection wrote the keys (the depths' float bits, culled splats last) and the identity order
        wp.utils.radix_sort_pairs(self._depth_keys, self._depth_order, n, 0, 31)  # positive float bits
        wp.launch(
            raster_kernels.gather_tile_counts_kernel,
            dim=n,
            inputs=[self._depth_order, self._tile_counts],
            outputs=[self._ordered_counts],
            device=device,
            record_tape=False,
        )
        wp.utils.array_scan(self._ordered_counts, self._ordered_offsets, inclusive=True)

    def _emit_pairs(self, n: int, device) -> None:
        """Clear the tile ranges and write one (tile, splat) pair per touched tile, in depth order, into the first
        ``capacity`` slots (the rest dropped, raising the overflow flag); sync-free, padding keys fill the slots
        first."""
        num_tiles = self._tiles_x * self._tiles_y
        self._tile_ranges.zero_()
        if self._sync_free:
            self._keys[: self._capacity].fill_(num_tiles)  # padding keys sort last and are skipped
        if n > 0:
            wp.launch(
                raster_kernels.emit_tile_keys_kernel,
                dim=whole_warps(n),  # their lanes share the work of each splat
                inputs=[
                    self._depth_order,
                    self._tile_rects,
                    self._ordered_offsets,
                    n,
                    self._tiles_x,
                    self._capacity,
                ],
                outputs=[self._keys, self._splat_ids, self._overflow],
                device=device,
                record_tape=False,
            )

    def _pair_count(self, n: int, width: int, height: int, device) -> int:
        """The number of entries :meth:`_sort_pairs` sorts: the pair count, read back to the host — the one sync —,
        or the capacity when sync-free. When the count outgrows the pair buffers, they grow and the pairs are
        emitted again."""
        if self._sync_free:
            return self._capacity
        count = int(self._ordered_offsets[n - 1 : n].numpy()[0]) if n > 0 else 0  # the one host sync
        if count < 0:
            raise WarpcageError("more than 2^31 tile intersections: render at a lower resolution or fewer splats")
        if count > self._capacity:
            self._capacity = int(math.ceil(count * self._growth))
            self._allocate(n, width, height, device)
            self._emit_pairs(n, device)
        return count

    def _sort_pairs(self, n: int, count: int, device) -> None:
        """Sort the first ``count`` pairs by tile (stable: depth order within each tile), find each tile's range
        and, on the CPU, gather the projected splats (colours included) in sorted order."""
        if count == 0:
            return
        num_tiles = self._tiles_x * self._tiles_y
        # tile indices (and the padding key num_tiles) fit in tile_bits bits: sort only those
        tile_bits = max(1, int(num_tiles).bit_length())
        wp.utils.radix_sort_pairs(self._keys, self._splat_ids, count, 0, tile_bits)
        wp.launch(
            raster_kernels.find_tile_ranges_kernel,
            dim=count,
            inputs=[self._keys, count, num_tiles],
            outputs=[self._tile_starts, self._tile_ends],
            device=device,
            record_tape=False,
        )
        if not device.is_cuda:
            wp.launch(
                raster_kernels.gather_sorted_splats_kernel,
                dim=count,
                inputs=[self._keys, self._splat_ids, num_tiles, self._record_vectors],
                outputs=[self._sorted_splats],
                device=device,
                record_tape=False,
            )

    def _projection_outputs(self) -> list[wp.array]:
        """The projection kernel's outputs: the records (as vec4), tile rectangles and counts, depth sort keys and
        order (the first N entries of the sort's buffers)."""
        return [self._record_vectors, self._tile_rects, self._tile_counts, self._depth_keys, self._depth_order]

    def _projected_splats(self) -> list[wp.array]:
        """The compositing kernels' view of the splats: the sorted pairs' splat indices, the projected records they
        index (what CUDA stages) and the sorted splats (CPU)."""
        return [self._splat_ids, self._record_vectors, self._sorted_splats]

    def _record_backward(
        self,
        tape: wp.Tape,
        background: wp.vec3,
        with_color: bool,
        inputs: tuple[wp.array, wp.array, wp.array, wp.array],
        sh_degree: int,
    ) -> None:
        """Put the backward of the latest render on ``tape`` as one function: the compositing backward into the
        gradient records, the colours' (SH) backward, then the projection's (Warp's generated adjoint). It refuses to
        run once this Rasterizer rendered again. ``inputs`` are (means, covariances, opacities, sh)."""
        means, covariances, opacities, sh = inputs
        device = means.device
        cam = self._camera_kernel
        token = self._render_token  # held by the tape while it holds this backward: see _outputs_in_use
        projected = self._projection_outputs()

        def backward() -> None:
            if token is not self._render_token:
                raise WarpcageError(
                    "this render's Rasterizer was called again before tape.backward(); "
                    "use one Rasterizer (or rasterize() call) per image on a tape"
                )
            self._composite_backward(
                background, with_color, (self._rgb.grad, self._alpha.grad, self._depth.grad), self._records.grad
            )
            if with_color:
                wp.launch(
                    sh_kernels.evaluate_sh_colors_backward_kernel,
                    dim=whole_warps(means.shape[0]),
                    inputs=[means, sh, int(sh_degree), cam.position, self._colors, self._colors.grad],
                    outputs=[means.grad, sh.grad],  # None (an empty array) for an input without gradient
                    device=device,
                    block_dim=sh_kernels.SH_BLOCK_THREADS,
                    record_tape=False,
                )
            wp.launch(  # what the tape would launch for a recorded projection
                projection_kernels.project_gaussians_kernel,
                dim=means.shape[0],
                inputs=[means, covariances, opacities, cam],
                outputs=projected,
                adj_inputs=[means.grad, covariances.grad, opacities.grad, projection_kernels.PinholeCamera()],
                adj_outputs=[self._record_vectors.grad, None, None, None, None],
                adjoint=True,
                device=device,
                record_tape=False,
            )

        # the arrays whose gradients the tape zeroes (tape.zero()): the images' and the records' in one array each
        images = self._images if with_color else self._alpha
        takes_gradient = [a for a in (means, covariances, opacities) if a.requires_grad]
        if with_color and sh.requires_grad:
            takes_gradient.append(sh)
        tape.record_func(backward, [images, self._records, *takes_gradient])

    def _composite_backward(
        self, background: wp.vec3, with_color: bool, adjoints: tuple[wp.array, wp.array, wp.array], records: wp.array
    ) -> None:
        """Add the compositing backward of the latest render for the pixel adjoints (∂L/∂rgb, ∂L/∂alpha,
        ∂L/∂depth) to the gradient records ``records`` (N × ``SPLAT_RECORD_FLOATS``): one launch on CUDA; on the
        CPU chunks of the tiles on the host threads, each into records of its own, summed in chunk order
        (``split_sums``: the same bits on any number of threads)."""
        width, height = cast(tuple[int, int], self._image_size)
        num_tiles = self._tiles_x * self._tiles_y
        kernel = raster_kernels.composite_tiles_backward_kernel
        device = wp.get_device(records.device)

        def composite_tiles(first: int, stop: int, outputs: Sequence[wp.array]) -> None:
            wp.launch(
                kernel,
                dim=(stop - first) * raster_kernels.BACKWARD_THREADS_PER_TILE,
                inputs=[
                    self._tile_starts,
                    *self._projected_splats(),
                    background,
                    width,
                    height,
                    self._tiles_x,
                    int(with_color),
                    first,
                    self._final_transmittance,
                    self._contributor_end,
                    *adjoints,
                ],
                outputs=list(outputs),
                device=device,
                block_dim=raster_kernels.BACKWARD_THREADS_PER_TILE,
                record_tape=False,
            )

        chunks = sum_chunks(num_tiles, _MIN_TILES_PER_PIECE, records.capacity)
        split_sums(num_tiles, chunks, [records], composite_tiles, device, kernel)

    def blending_weights(self) -> wp.array:
        """Per splat, Σ_p α_i T_i over the pixels of the latest render: how much of the image each splat makes
        (0 for culled, occluded or off-screen splats). Shape [N] float32, a new array; no tape involved.

        Raises:
            WarpcageError: before any render, or after an ``alpha_only`` one (it keeps no depth record).
        """
        if self._image_size is None or not self._last_with_color:
            raise WarpcageError("blending_weights() needs a previous colour (not alpha_only) render")
        width, height = self._image_size
        n, device = max(self._n, 0), self._device
        records = wp.zeros((n, projection_kernels.SPLAT_RECORD_FLOATS), dtype=wp.float32, device=device)
        image = (height, width)
        adjoints = (
            wp.zeros(image, dtype=wp.vec3, device=device),
            wp.zeros(image, dtype=wp.float32, device=device),
            wp.ones(image, dtype=wp.float32, device=device),  # ∂depth/∂z_i = Σ_p α_i T_i
        )
        self._composite_backward(wp.vec3(0.0, 0.0, 0.0), True, adjoints, records)
        weights = wp.empty(n, dtype=wp.float32, device=device)
        if n > 0:
            wp.copy(weights, records[:, _RECORD_COLUMNS["depths"][0]])  # the depth gradients
        return weights

    # ---------------------------------------------------------------- render
    def __call__(
        self,
        means: wp.array,
        covariances: wp.array,
        opacities: wp.array,
        sh: wp.array,
        camera: Camera,
        *,
        sh_degree: int,
        background: Sequence[float] = (0.0, 0.0, 0.0),
        alpha_only: bool = False,
    ) -> DeviceRender:
        """Render; same arguments and result as :func:`rasterize`."""
        n, bg = _check_inputs(means, covariances, opacities, sh, camera, sh_degree, background)
        device = means.device
        width, height = camera.width, camera.height
        self._allocate(n, width, height, device)
        self._render_token = object()  # this call's: a later call makes its backward refuse to run
        tape = active_tape()
        wants_grad = n > 0 and tape is not None and any(a.requires_grad for a in (means, covariances, opacities, sh))
        if camera is not self._camera:  # Camera is immutable: convert once per camera object
            self._camera, self._camera_kernel = camera, _camera_struct(camera)
        cam = self._camera_kernel
        num_tiles = self._tiles_x * self._tiles_y

        with_color = not alpha_only
        self._last_with_color = with_color

        # 1: projection (its adjoint, Warp's, runs in the backward this call puts on the tape)
        wp.launch(
            projection_kernels.project_gaussians_kernel,
            dim=n,
            inputs=[means, covariances, opacities, cam],
            outputs=self._projection_outputs(),
            device=device,
            record_tape=False,
        )
        # 2: binning. Everything that does not need the pair count (the colours, the zeroed gradients, the pairs
        # themselves) is queued before the count is read back, so that after that sync the host queues only the
        # pair sort and the compositing.
        self._order_by_depth(n, device)
        if with_color:
            wp.launch(
                sh_kernels.evaluate_sh_colors_kernel,
                dim=whole_warps(n),
                inputs=[means, sh, int(sh_degree), cam.position],
                outputs=[self._colors],
                device=device,
                block_dim=sh_kernels.SH_BLOCK_THREADS,
                record_tape=False,  # its backward runs in the render's backward
            )
        if wants_grad:  # the gradient records and the images' gradients, in two memsets
            self._records.grad.zero_()
            (self._images if with_color else self._alpha).grad.zero_()
        self._emit_pairs(n, device)
        count = self._pair_count(n, width, height, device)
        num_intersections = None if self._sync_free else count
        self._sort_pairs(n, count, device)

        # 3: compositing
        def composite_tiles(first: int, stop: int) -> None:
            wp.launch(
                raster_kernels.composite_tiles_forward_kernel,
                dim=(stop - first) * _PIXELS_PER_TILE,
                inputs=[
                    self._tile_starts,
                    self._tile_ends,
                    *self._projected_splats(),
                    bg,
                    width,
                    height,
                    self._tiles_x,
                    int(with_color),
                    first,
                ],
                outputs=[self._rgb, self._alpha, self._depth, self._final_transmittance, self._contributor_end],
                device=device,
                block_dim=_PIXELS_PER_TILE,
                record_tape=False,
            )

        # every pixel is its own: on the CPU, slices of the tiles on the host threads
        split_launch(
            num_tiles,
            composite_tiles,
            wp.get_device(device),
            raster_kernels.composite_tiles_forward_kernel,
            min_rows=_MIN_TILES_PER_PIECE,
            pieces_per_thread=_PIECES_PER_THREAD,
        )

        # 4: the render's backward on the tape (compositing, colours, projection)
        if wants_grad and tape is not None:  # wants_grad implies a tape
            self._record_backward(tape, bg, with_color, (means, covariances, opacities, sh), sh_degree)

        return DeviceRender(
            rgb=self._rgb if with_color else None,
            alpha=self._alpha,
            depth=self._depth if with_color else None,
            means2d=self._means2d,
            conics=self._conics,
            depths=self._depths,
            colors=self._colors,
            tile_counts=self._tile_counts,
            num_intersections=num_intersections,
        )


#: Most (device, width, height) keys whose buffers :func:`rasterize` keeps between calls (least recently used
#: first out).
RASTERIZE_CACHE_KEYS = 4
#: Most cached Rasterizers per key; past it, a call whose cached buffers are all in use gets uncached ones.
RASTERIZE_CACHE_DEPTH = 4
_rasterize_cache: collections.OrderedDict[tuple[str, int, int], list[Rasterizer]] = collections.OrderedDict()


def _cached_rasterizer(device: wp.Device, width: int, height: int) -> Rasterizer:
    """A cached Rasterizer for this device and image size whose previous outputs nobody holds any more (no
    DeviceRender, array or tape refers to them), else a new one (cached while the key holds fewer than
    :data:`RASTERIZE_CACHE_DEPTH`)."""
    key = (str(device), int(width), int(height))
    pool = _rasterize_cache.pop(key, [])
    _rasterize_cache[key] = pool  # most recently used last
    while len(_rasterize_cache) > RASTERIZE_CACHE_KEYS:
        _rasterize_cache.popitem(last=False)
    for rasterizer in pool:
        if not rasterizer._outputs_in_use():
            return rasterizer
    rasterizer = Rasterizer()
    if len(pool) < RASTERIZE_CACHE_DEPTH:
        pool.append(rasterizer)
    return rasterizer


def clear_rasterize_cache() -> None:
    """Drop the buffers :func:`rasterize` keeps between calls (they are freed once nothing else holds them)."""
    _rasterize_cache.clear()


def rasterize(
    means: wp.array,
    covariances: wp.array,
    opacities: wp.array,
    sh: wp.array,
    camera: Camera,
    *,
    sh_degree: int,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    alpha_only: bool = False,
    device: Devicelike = None,
) -> DeviceRender:
    """Render splats into ``camera`` with differentiable front-to-back alpha compositing.

    Conventions are gsplat's / 3DGS's: OpenCV pinhole, pixel centres at +0.5, EWA projection with the Jacobian
    clamped to 1.3× the half-FOV and +0.3 on the 2D covariance diagonal, α = min(0.999, o·exp(−½dᵀΣ2D⁻¹d)),
    α < 1/255 skipped, compositing stops before T < 1e-4, 16×16 tiles. Splats with z < 0.01, non-finite data,
    det Σ2D <= 0, opacity < 1/255, or no pixel in reach are culled (they get zero gradients).

    The buffers are cached per device and image size (:data:`RASTERIZE_CACHE_KEYS` sizes, least recently used
    dropped; :func:`clear_rasterize_cache` frees them): a call reuses them only when nothing holds the
    outputs of their previous call any more, so several renders can live on one tape at once. A loop that
    renders one view repeatedly is as fast with a :class:`Rasterizer` of its own.

    Args:
        means: Splat centres in world space, shape [N], vec3.
        covariances: World-space covariances (full symmetric 3×3, world units²), shape [N], mat33.
        opacities: Activated opacities in [0, 1], shape [N], float32.
        sh: Raw SH coefficients, shape [N, K], vec3, K >= (sh_degree + 1)² (extra coefficients ignored);
            colour = max(Σ_k c_k Y_k(dir) + 0.5, 0), dir = normalise(mean − camera centre), 3DGS basis.
        camera: OpenCV pinhole camera (its width × height is the image size).
        sh_degree: SH degree used, 0..3.
        background: RGB added with weight T_final.
        alpha_only: Composite coverage only (no SH evaluation, no colour or depth image: ``rgb`` and ``depth``
            of the result are None); what a silhouette loss needs, and cheaper.
        device: Must be None or the inputs' device (kept for API symmetry; the inputs' device is used).

    Returns:
        A :class:`DeviceRender` with ``rgb`` (H, W) vec3, ``alpha`` (H, W) and ``depth`` (H, W) float32 (the
        alpha-weighted camera-space z, not normalised by alpha), plus the projected splats. Under an active
        ``wp.Tape`` whose inputs require grad, ``tape.backward`` fills their ``.grad`` from the gradients of all
        three images.
    """
    if device is not None and isinstance(means, wp.array) and wp.get_device(device) != means.device:
        raise SplatDataError(f"device {device} differs from the inputs' device {means.device}")
    if not isinstance(means, wp.array) or not isinstance(camera, Camera):
        rasterizer = Rasterizer()  # let the call report the bad input
    else:
        rasterizer = _cached_rasterizer(means.device, camera.width, camera.height)
    return rasterizer(
        means, covariances, opacities, sh, camera, sh_degree=sh_degree, background=background, alpha_only=alpha_only
    )


def render(
    splats: GaussianSplats,
    camera: Camera,
    *,
    device: Devicelike = None,
    background: Sequence[float] = (0.0, 0.0, 0.0),
) -> RenderedImage:
    """Render a host splat set (no gradients) and return the images as numpy arrays.

    Args:
        splats: Splats in the 3DGS parametrisation; validated (finite values, unit quaternions) first.
        camera: OpenCV pinhole camera.
        device: Warp device to render on; None means Warp's default device.
        background: RGB behind the splats.

    Returns:
        :class:`RenderedImage` with rgb (H, W, 3), alpha (H, W) and alpha-weighted depth (H, W), float32.
    """
    splats.validate()
    arrays = splats.to_device(device)
    out = rasterize(
        arrays.means,
        arrays.covariances,
        arrays.opacities,
        arrays.sh,
        camera,
        sh_degree=arrays.sh_degree,
        background=background,
    )
    return out.numpy()
