"""Sketch-guided optimisation of the cage (paper §3.4): silhouette loss + regularisers, Adam on the device.

One iteration, every array on the device and nothing read back to the host:

    cage parameters ──CageControl──▶ V' ──CageMap──▶ μ', J ──JΣJᵀ──▶ Σ' ──rasterize──▶ alpha
    loss = α · mean_p (alpha_p − target_p)² + regularisers (+ :class:`LossTerm` objects: diffusion guidance)
    tape.backward(loss); Adam step on the cage parameters

The splats, the cage map and the Poisson factorisation come from one :class:`~warpcage.rig.CageRig`; the
step's outputs are allocated once. The loss history and IoU are written into device arrays by kernels and read
back only every ``check_every`` iterations (progress line, plateau test) and at the end. On CUDA the iteration
is captured once as a CUDA graph and replayed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
import warnings
from typing import Any, Callable, ContextManager, Protocol, Sequence, cast, runtime_checkable

import numpy as np
import warp as wp

from .cage import Cage
from .cage_control import CageControl, ControlMode, count_flipped_faces
from .camera import Camera
from .coordinates import TablePrecision, available_memory_bytes
from .deformation import NEEDLE_GROWTH, check_max_anisotropy, needle_mask, tangle_summary
from .errors import SketchError, WarpcageError, WarpcageWarning
from .geometry import bbox_diagonal
from .image_losses import launch_per_pixel
from .kernels import adam as adam_kernels
from .kernels import losses as loss_kernels
from .kernels import njf as njf_kernels
from .proxy import SilhouetteProxy, silhouette_proxy
from .rendering import DeviceRender, Rasterizer, RenderedImage
from .rig import CageRig
from .sketch import silhouette_iou
from .splats import DeviceSplats, GaussianSplats

__all__ = ["Adam", "Deformer", "LossTerm", "LossWeights", "OptimizationResult", "count_needle_splats"]

#: ``Deformer(half_tables=None)`` makes the float16 table copies when they take at most this share of the
#: device's free memory.
HALF_TABLE_MEMORY_FRACTION = 0.25


# ---------------------------------------------------------------------------------------------- Adam
class Adam:
    """Adam (Kingma & Ba 2015) over Warp arrays, moments in float32, step counter on the device.

    Works for any float32-based dtype (float32, vec3, mat33, ...): each parameter is viewed as a flat float32
    array. :meth:`step` reads each parameter's ``.grad``. Keeping the step counter on the device lets an
    iteration be captured as a CUDA graph.

    Args:
        params: Arrays to optimise in place, each with ``requires_grad=True``, all on one device.
        lr: Learning rate (the paper uses 0.002).
        betas: Decay rates of the first and second moments.
        eps: Denominator offset.
    """

    def __init__(
        self,
        params: Sequence[wp.array],
        *,
        lr: float = 0.002,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        if not params:
            raise WarpcageError("Adam needs at least one parameter array")
        self.device = params[0].device
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self._flat = []
        for p in params:
            if p.grad is None:
                raise WarpcageError("every Adam parameter needs requires_grad=True")
            if p.device != self.device:
                raise WarpcageError("Adam parameters must share one device")
            value, grad = p.view(wp.float32).flatten(), p.grad.view(wp.float32).flatten()
            self._flat.append((value, grad, wp.zeros_like(value), wp.zeros_like(value)))
        self.step_count = wp.zeros(1, dtype=wp.int32, device=self.device)

    def step(self) -> None:
        """One update of every parameter from its current ``.grad`` (no host synchronisation)."""
        for value, grad, m, v in self._flat:
            wp.launch(
                adam_kernels.adam_step_kernel,
                dim=value.shape[0],
                inputs=[grad, self.step_count, self.lr, self.betas[0], self.betas[1], self.eps],
                outputs=[m, v, value],
                device=self.device,
                record_tape=False,
            )
        wp.launch(
            adam_kernels.increment_counter_kernel,
            dim=1,
            inputs=[self.step_count],
            device=self.device,
            record_tape=False,
        )

    def reset(self) -> None:
        """Zero the moments and the step counter."""
        for _, _, m, v in self._flat:
            m.zero_()
            v.zero_()
        self.step_count.zero_()


# ---------------------------------------------------------------------------------------------- loss
@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (the loss is a sum of weight × term).

    Attributes:
        silhouette: α of the paper: weight of mean_p (alpha_p − target_p)² (the paper uses 10000).
        rotation_smoothness: ``dnjf``: Σ over adjacent faces of (ℓ_e/d_e)·‖R_i − R_j‖²_F.
        stretch: ``dnjf``: area-weighted mean ‖S_i − I‖²_F.
        jacobian: ``njf``: area-weighted mean ‖M_i − J_i‖²_F.
        laplacian: every control: area-weighted mean ‖∇(x − x_rest)‖²_F of the cage displacement (a Dirichlet
            energy; the only smoothness term of ``vertices`` control).
    """

    silhouette: float = 10000.0
    rotation_smoothness: float = 20.0
    stretch: float = 200.0
    jacobian: float = 200.0
    laplacian: float = 200.0


@runtime_checkable
class LossTerm(Protocol):
    """A further loss term a :class:`Deformer` adds every iteration: the extension point of the loss.

    ``add_to`` runs inside the iteration's ``wp.Tape``; it renders or reads the iteration's deformed splats
    and adds weight × term into ``loss`` (shape [1] float32) with recorded kernel launches, so the gradient
    reaches the cage. :class:`warpcage.guidance.SDSLoss` (score distillation) is the worked example.

    Attributes:
        capturable: True when ``add_to`` only launches kernels on fixed arrays (no host reads, no new
            uploads): the iteration can then be captured as a CUDA graph. A term that runs a model on the
            host (SDS) is not capturable.
    """

    capturable: bool

    def add_to(self, loss: wp.array, splats: DeviceSplats, rig: CageRig) -> None:
        """Add this term for the iteration's deformed ``splats`` (device arrays of ``rig``'s bound splats;
        render them with :meth:`CageRig.render <warpcage.rig.CageRig.render>`)."""


# ---------------------------------------------------------------------------------------------- result
@dataclasses.dataclass(frozen=True)
class OptimizationResult:
    """What :meth:`Deformer.run` produced: the optimised cage, the splats it gives, renders and histories.

    Attributes:
        splats: The deformed splats (exact host deformation with SH rotation), world space.
        rest_cage_vertices: Rest cage vertices (V, 3) float64.
        cage_vertices: Optimised cage vertices (V, 3) float64, same order.
        faces: Cage triangles (F, 3) int32.
        before: Colour render of the rest splats from the sketch camera (host, no depth).
        after: Colour render of the deformed splats from the sketch camera (host, no depth).
        metrics: Scalar results (``iou_before``, ``iou_after``, ``sil_loss_before``, ``sil_loss_after``,
            ``iterations``, ``seconds``, ``seconds_per_iteration``, ``device``, ``control``, ``kind``,
            ``coordinates``, ``table_precision``, ``cuda_graph``, ``n_gaussians``, ``cage_vertices``,
            ``cage_self_intersections``,
            ``flipped_cage_faces``, ``needle_splats`` (see :func:`count_needle_splats`), ``inverted_splats``
            (det J < 0), ``needle_guard_clamped``, ``splats_outside_cage``, ``outside_fraction``
            (opacity-weighted), ``splats_static`` / ``splats_in_band`` (``outside="static"``: held still /
            blended), ``proxy_splats``, ...).
        loss_history: Total loss per iteration, shape (iterations,).
        silhouette_loss_history: Weighted silhouette term per iteration, shape (iterations,).
        iou_history: Silhouette IoU (threshold 0.5) per iteration, shape (iterations,).
    """

    splats: GaussianSplats
    rest_cage_vertices: np.ndarray
    cage_vertices: np.ndarray
    faces: np.ndarray
    before: RenderedImage
    after: RenderedImage
    metrics: dict
    loss_history: np.ndarray
    silhouette_loss_history: np.ndarray
    iou_history: np.ndarray


def count_needle_splats(rest: GaussianSplats, deformed: GaussianSplats, *, growth: float = NEEDLE_GROWTH) -> int:
    """Needles the deformation created: splats whose largest/smallest scale ratio is more than ``growth``
    (default :data:`warpcage.deformation.NEEDLE_GROWTH` = 3) times their own rest ratio.

    Anisotropy a splat had at rest never counts (a flat disc stays a disc, not a needle), nor do rotations or
    uniform scaling; see :func:`warpcage.deformation.needle_mask`.

    Args:
        rest: Rest splats.
        deformed: The same splats deformed (same count and order).
        growth: Allowed growth factor of each splat's anisotropy before it counts as a needle.
    """
    if len(rest) != len(deformed):
        raise WarpcageError(f"rest and deformed splats differ in count ({len(rest)} vs {len(deformed)})")
    return int(needle_mask(rest.log_scales, deformed.log_scales, growth=growth).sum())


# ---------------------------------------------------------------------------------------------- deformer
class Deformer:
    """Optimise a cage so the deformed splats' silhouette from ``camera`` matches ``target``.

    Args:
        rig: The splats bound to their rest cage (:class:`~warpcage.rig.CageRig`; its kind, outside policy,
            coordinates mode and device are the deformer's). One rig serves any number of deformers.
        camera: The sketch view (OpenCV pinhole).
        target: Target silhouette coverage, shape (H, W) float in [0, 1] at the camera's resolution
            (``warpcage.sketch.load_sketch``).
        control: Cage parametrisation: ``"dnjf"`` (decomposed NJF, the paper's method), ``"njf"`` (free per-face
            Jacobians) or ``"vertices"`` (cage vertices directly).
        lr: Adam learning rate (paper: 0.002). Parameters in world units (vertex offsets, the global
            translation of ``dnjf``/``njf``) use it multiplied by the cage's bounding-box diagonal.
        weights: Loss weights (:class:`LossWeights`).
        loss_terms: Further :class:`LossTerm` objects added every iteration (diffusion guidance).
        max_anisotropy: Needle guard of the final deformation (see :func:`warpcage.deformation.clamp_anisotropy`):
            bound each splat's max/min scale ratio to this factor over its rest ratio; None (default) off.
        cuda_graph: Capture :meth:`step` as a CUDA graph and replay it (None: on CUDA when every loss term is
            capturable and the device has a memory pool; False: launch kernel by kernel).
        proxy: Iterate on a :mod:`silhouette proxy <warpcage.proxy>` of the rig (the few splats that keep
            the sketch view's silhouette) and apply the final cage once to every splat: None (default) when
            there are no ``loss_terms`` (the proxy keeps the sketch view only; guidance renders other views) and
            the device is the CPU or the rig recomputes its coordinates (its tables did not fit: a large scene),
            True on any device, False never, or a :class:`~warpcage.proxy.SilhouetteProxy` of this rig and
            camera to use. No proxy is used when none is smaller than half the rig.
        pinned: Cage vertices (indices, or a (V,) bool mask) held exactly at rest — a hard constraint of the
            Poisson solve (``dnjf``/``njf``) or of the vertex offsets (``vertices``), e.g. where a statue meets
            its pedestal. With pins the global translation of ``dnjf``/``njf`` is off (it would move them).
        half_tables: Iterate with float16 copies of the loop rig's dense coordinate tables
            (:meth:`~warpcage.coordinates.CageMap.half_tables`: half the memory traffic of the cage map, the
            largest cost of an iteration on a GPU; f and J within ~1e-4 of the cage's size); the final cage is
            applied with the float32 tables. None (default): on CUDA when the map is dense and the copies fit
            in a quarter of the free device memory; True (dense maps only); False never.

    The loop renders coverage only (``alpha_only``). Per iteration nothing is read back to the host on CUDA; on
    the CPU the rasterizer reads one pair count.

    Attributes:
        proxy: The :class:`~warpcage.proxy.SilhouetteProxy` iterated on, or None (all splats).
        loop_rig: The rig each iteration deforms: ``proxy.rig``, or ``rig``.
        table_precision: The coordinate tables each iteration reads, ``"float16"`` or ``"float32"``.
    :meth:`run` emits one :class:`~warpcage.errors.WarpcageWarning` when the optimised cage is tangled
    (self-intersecting, inside out, or inverting splats; :func:`warpcage.deformation.tangle_summary`).
    """

    def __init__(
        self,
        rig: CageRig,
        camera: Camera,
        target: np.ndarray,
        *,
        control: ControlMode = "dnjf",
        lr: float = 0.002,
        weights: LossWeights = LossWeights(),  # noqa: B008 - a frozen dataclass
        loss_terms: Sequence[LossTerm] = (),
        max_anisotropy: float | None = None,
        cuda_graph: bool | None = None,
        proxy: bool | SilhouetteProxy | None = None,
        pinned: np.ndarray | None = None,
        half_tables: bool | None = None,
    ):
        if not isinstance(rig, CageRig):
            raise WarpcageError(f"Deformer needs a CageRig (warpcage.CageRig(splats, cage)), got {type(rig).__name__}")
        if control not in ("dnjf", "njf", "vertices"):
            raise WarpcageError(f"control must be 'dnjf', 'njf' or 'vertices', got {control!r}")
        for term in loss_terms:
            if not isinstance(term, LossTerm):
                raise WarpcageError(f"loss terms need add_to() and capturable, got {type(term).__name__}")
        check_max_anisotropy(max_anisotropy)
        target = np.asarray(target, dtype=np.float32)
        if target.shape != (camera.height, camera.width):
            raise SketchError(
                f"target silhouette has shape {target.shape}, the camera is {camera.height}x{camera.width} (H x W)"
            )
        if not np.all(np.isfinite(target)) or target.min() < 0.0 or target.max() > 1.0:
            raise SketchError("target silhouette values must be finite and in [0, 1]")
        if target.max() < 0.5:
            raise SketchError("target silhouette is empty (no pixel above 0.5)")
        self.rig = rig
        self.device = rig.device
        self.control, self.weights, self.camera = control, weights, camera
        self.loss_terms = tuple(loss_terms)
        self.max_anisotropy = max_anisotropy
        solver = rig.poisson if pinned is None else rig.pinned_poisson(pinned)
        self.pinned = solver.pinned
        self.cage_control = CageControl(rig.rest_vertices, rig.faces, control=control, solver=solver)
        self.target_numpy = target
        self.target = wp.array(target, dtype=wp.float32, device=self.device)
        if isinstance(proxy, SilhouetteProxy):
            if proxy.parent is not rig or proxy.camera != camera:
                raise WarpcageError("the SilhouetteProxy was made for another rig or camera")
            self.proxy: SilhouetteProxy | None = proxy
        else:
            # automatic: on the CPU or for a rig too large for dense tables, and only for the sketch view's loss
            # (the proxy keeps that view alone)
            slow_map = not self.device.is_cuda or rig.coordinates == "recompute"
            wants_proxy = (slow_map and not self.loss_terms) if proxy is None else bool(proxy)
            self.proxy = silhouette_proxy(rig, camera) if wants_proxy else None
        self.loop_rig = rig if self.proxy is None else self.proxy.rig
        loop_map = self.loop_rig.cage_map
        if half_tables and loop_map.coordinates != "dense":
            raise WarpcageError("half_tables=True needs a rig with dense coordinates (coordinates='dense')")
        if half_tables is None:
            fits = loop_map.half_table_bytes <= HALF_TABLE_MEMORY_FRACTION * available_memory_bytes(self.device)
            half_tables = self.device.is_cuda and loop_map.coordinates == "dense" and fits
        self.table_precision: TablePrecision = "float16" if half_tables else "float32"
        if half_tables:
            loop_map.half_tables()  # made now: a step captured as a CUDA graph may not read anything back

        # dnjf/njf fix each component's centroid (the Poisson gauge); a global translation restores that freedom.
        self.translation = wp.zeros(1, dtype=wp.vec3, device=self.device, requires_grad=True)
        diagonal = bbox_diagonal(rig.rest_vertices)
        self.optimizer = Adam(list(self.cage_control.parameters), lr=lr * (diagonal if control == "vertices" else 1.0))
        translating = control != "vertices" and not len(self.pinned)  # a translation would move the pins
        self.translation_optimizer = Adam([self.translation], lr=lr * diagonal) if translating else None

        # per-step outputs, allocated once and rewritten every iteration
        n = len(self.loop_rig.rest)
        self._step_means = wp.zeros(n, dtype=wp.vec3, device=self.device, requires_grad=True)
        self._step_jacobians = wp.zeros(n, dtype=wp.mat33, device=self.device, requires_grad=True)
        self._step_covariances = wp.zeros(n, dtype=wp.mat33, device=self.device, requires_grad=True)
        self.loss = wp.zeros(1, dtype=wp.float32, device=self.device, requires_grad=True)
        self.silhouette_loss = wp.zeros(1, dtype=wp.float32, device=self.device, requires_grad=True)
        self._counts = wp.zeros(2, dtype=wp.int32, device=self.device)
        self._iteration = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._history = wp.zeros((3, 1), dtype=wp.float32, device=self.device)  # loss, silhouette, IoU rows
        self._tape: wp.Tape | None = None  # the latest iteration's tape (holds its intermediate arrays)
        self._alpha: wp.array | None = None

        # On CUDA the loop's rasterizer never synchronises (fixed pair capacity, overflow flag checked every
        # ``check_every`` iterations); size it from one counted render of the rest pose, with headroom, and
        # render once so its buffers exist before a graph is captured.
        self.rasterizer = Rasterizer(sync_free=self.device.is_cuda)
        if self.device.is_cuda:
            loop_splats = self.loop_rig.deform_on_device(self.deformed_cage())[0]
            probe = self.loop_rig.render(camera, loop_splats, alpha_only=True)
            self.rasterizer.reserve(int(1.5 * cast(int, probe.num_intersections)) + 4096)
            self.loop_rig.render(camera, loop_splats, rasterizer=self.rasterizer, alpha_only=True)
        wants_graph = self.device.is_cuda and all(term.capturable for term in self.loss_terms)
        wants_graph = wants_graph and wp.is_mempool_enabled(self.device)
        if cuda_graph and not wants_graph:
            raise WarpcageError("cuda_graph=True needs a CUDA device with a memory pool and capturable loss terms only")
        self.cuda_graph = wants_graph if cuda_graph is None else bool(cuda_graph)
        self._graph_chosen_automatically = cuda_graph is None
        self._graph: Any = None

    # ------------------------------------------------------------------------------------------ pieces
    def start_from(self, cage_vertices: np.ndarray) -> None:
        """Warm start: set the parameters so the cage starts at ``cage_vertices`` (V, 3) (e.g. the previous
        keyframe's result); the optimiser's moments are reset."""
        vertices = np.asarray(cage_vertices, dtype=np.float64)
        self.cage_control.set_from_vertices(vertices)
        if self.translation_optimizer is not None:  # control != "vertices" and no pins
            offset = (vertices - self.cage_control.deformed_vertices_numpy()).mean(axis=0)
            self.translation.assign(np.array([offset], dtype=np.float32))
            self.translation_optimizer.reset()
        self.optimizer.reset()

    def deformed_cage(self) -> wp.array:
        """Deformed cage vertices of the current parameters, world units, shape [V] vec3 (recorded on an
        active tape)."""
        vertices = self.cage_control.deformed_vertices()
        if self.control == "vertices":
            return vertices
        moved = wp.empty_like(vertices, requires_grad=True)
        wp.launch(
            njf_kernels.translate_vertices_kernel,
            dim=vertices.shape[0],
            inputs=[vertices, self.translation],
            outputs=[moved],
            device=self.device,
        )
        return moved

    def deformed_splats(self, cage_vertices: wp.array | None = None) -> DeviceSplats:
        """All bound splats of the rig deformed by ``cage_vertices`` (default: the current parameters' cage),
        on the device: μ', Σ' = J Σ Jᵀ, rest opacities and SH; recorded on an active tape. New arrays."""
        return self.rig.deform_on_device(self.deformed_cage() if cage_vertices is None else cage_vertices)[0]

    def render(
        self,
        camera: Camera | None = None,
        *,
        rasterizer: Rasterizer | None = None,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> DeviceRender:
        """Render all splats deformed by the current cage (SH not rotated) from ``camera`` (default: the
        sketch view), in colour, into ``rasterizer`` (default: a new one)."""
        return self.rig.render(
            camera or self.camera, self.deformed_splats(), background=background, rasterizer=rasterizer
        )

    def _forward(self) -> None:
        self.loss.zero_()
        self.silhouette_loss.zero_()
        cage_vertices = self.deformed_cage()
        splats, _ = self.loop_rig.deform_on_device(
            cage_vertices,
            out=(self._step_means, self._step_jacobians, self._step_covariances),
            tables=self.table_precision,
        )
        out = self.loop_rig.render(self.camera, splats, rasterizer=self.rasterizer, alpha_only=True)
        self._alpha = out.alpha
        launch_per_pixel(
            loss_kernels.silhouette_loss_kernel,
            inputs=[out.alpha, self.target, self.weights.silhouette],
            outputs=[self.silhouette_loss],
            device=self.device,
        )
        wp.launch(
            loss_kernels.accumulate_loss_kernel,
            dim=1,
            inputs=[self.silhouette_loss],
            outputs=[self.loss],
            device=self.device,
        )
        w, control = self.weights, self.cage_control
        if self.control == "dnjf":
            if w.rotation_smoothness:
                control.add_rotation_smoothness(self.loss, w.rotation_smoothness)
            if w.stretch:
                control.add_stretch_penalty(self.loss, w.stretch)
        elif self.control == "njf" and w.jacobian:
            control.add_jacobian_penalty(self.loss, w.jacobian)
        if w.laplacian:
            control.add_laplacian_smoothness(self.loss, cage_vertices, w.laplacian)
        for term in self.loss_terms:
            term.add_to(self.loss, splats, self.loop_rig)

    def _record_step(self) -> None:
        """Forward, backward, Adam and history of one iteration: kernel launches only."""
        tape = wp.Tape()
        with tape:
            self._forward()
        tape.backward(self.loss)
        self.optimizer.step()
        if self.translation_optimizer is not None:
            self.translation_optimizer.step()
        self._counts.zero_()
        alpha = cast(wp.array, self._alpha)  # set by self._forward()
        launch_per_pixel(
            loss_kernels.silhouette_overlap_kernel,
            inputs=[alpha, self.target, 0.5],
            outputs=[self._counts],
            device=self.device,
        )
        wp.launch(
            loss_kernels.record_history_kernel,
            dim=1,
            inputs=[self.loss, self.silhouette_loss, self._counts, self._iteration],
            outputs=[self._history[0], self._history[1], self._history[2]],
            device=self.device,
        )
        wp.launch(adam_kernels.increment_counter_kernel, dim=1, inputs=[self._iteration], device=self.device)
        tape.zero()
        self._tape = tape

    def step(self) -> None:
        """One optimisation iteration (forward, backward, Adam, history), all on the device.

        With ``cuda_graph`` the first call captures the iteration and every call replays it.
        """
        if not self.cuda_graph:
            self._record_step()
            return
        if self._graph is None:
            try:
                with wp.ScopedCapture(device=self.device) as capture:
                    self._record_step()
            except Exception as exc:  # noqa: BLE001 - any capture failure: fall back to plain launches
                if not self._graph_chosen_automatically:
                    raise WarpcageError(f"capturing the iteration as a CUDA graph failed: {exc}") from exc
                warnings.warn(
                    WarpcageWarning(f"CUDA graph capture failed ({exc}); iterating launch by launch instead"),
                    stacklevel=2,
                )
                self.cuda_graph = False
                self._record_step()
                return
            self._graph = capture.graph
        wp.capture_launch(self._graph)

    def _allocate_history(self, iterations: int) -> None:
        """Fresh (loss, silhouette, IoU) history rows of ``iterations`` entries (a new graph is captured)."""
        self._history = wp.zeros((3, max(iterations, 1)), dtype=wp.float32, device=self.device)
        self._iteration.zero_()
        self._graph = None

    # ------------------------------------------------------------------------------------------ loop
    def run(
        self,
        iterations: int = 2000,
        *,
        patience: int = 200,
        min_improvement: float = 1e-3,
        check_every: int = 25,
        progress: bool = True,
        on_step: Callable[[int, np.ndarray | None], None] | None = None,
        lock: ContextManager | None = None,
    ) -> OptimizationResult:
        """Optimise for up to ``iterations`` Adam steps and return the result.

        Every ``check_every`` iterations the history is read back once (one small synchronisation): a progress
        line is printed (to stderr) and the run stops early when the best total loss has improved by less
        than ``min_improvement`` (relative) over the last ``patience`` iterations.

        Args:
            iterations: Most Adam steps (the paper runs 2000).
            patience: Plateau window, iterations (0 disables early stopping).
            min_improvement: Relative loss improvement that counts as progress over the window.
            check_every: Iterations between host reads of the history.
            progress: Print progress lines to stderr.
            on_step: Called after every step, outside ``lock``, with the number of steps done and the host copy
                of the (loss, silhouette loss, IoU) history rows read at that step (None between reads):
                progress displays and previews; an exception it raises ends the run (nothing is returned).
            lock: Held around the run's device work (the rest render, each step, the result): a program that
                renders this rig from other threads meanwhile passes the lock it renders under.
        """
        if iterations < 0:
            raise WarpcageError(f"iterations must be >= 0, got {iterations}")
        if check_every < 1:
            raise WarpcageError(f"check_every must be >= 1, got {check_every}")
        guard = contextlib.nullcontext() if lock is None else lock
        start = time.perf_counter()
        with guard:
            before = self.rig.render(self.camera).numpy(depth=False)
            self._allocate_history(iterations)
        sil_before = float(self.weights.silhouette * np.mean((before.alpha - self.target_numpy) ** 2))
        iou_before = silhouette_iou(before.alpha, self.target_numpy)
        done = 0
        history = None  # the latest host copy of the history rows
        while done < iterations:
            checking = (done + 1) % check_every == 0 or done + 1 == iterations
            with guard:
                self.step()
                done += 1
                if checking:
                    if self.rasterizer.overflowed():  # grown: the next iteration captures a new graph
                        self._graph = None
                    history = self._history.numpy()
            if on_step is not None:
                on_step(done, history if checking else None)
            if checking and history is not None:
                losses = history[0, :done]
                if progress:
                    print(
                        f"  iter {done:5d}/{iterations}  loss {losses[-1]:10.4g}  IoU {history[2, done - 1]:.4f}  "
                        f"{time.perf_counter() - start:6.1f} s",
                        file=sys.stderr,
                        flush=True,
                    )
                if patience and done > patience:
                    if losses.min() > losses[: done - patience].min() * (1.0 - min_improvement):
                        break
        with guard:
            wp.synchronize_device(self.device)
            result, tangle = self._result(done, time.perf_counter() - start, before, sil_before, iou_before, history)
        if tangle is not None:
            warnings.warn(WarpcageWarning(tangle, path=self.rig.cage.source_path), stacklevel=2)
        return result

    def _result(
        self,
        iterations: int,
        seconds: float,
        before: RenderedImage,
        sil_before: float,
        iou_before: float,
        history: np.ndarray | None = None,
    ) -> tuple[OptimizationResult, str | None]:
        """The result of the current cage: host splats, renders, metrics (seven host↔device copies; one more
        when ``history``, the host copy of the history rows after ``iterations`` steps, is not given)."""
        cage_device = self.deformed_cage()
        cage_vertices = cage_device.numpy().astype(np.float64)
        deformed, report, deformed_device = self.rig.deform(cage_device, max_anisotropy=self.max_anisotropy)
        after = self.rig.render(self.camera, deformed_device).numpy(depth=False)
        target = self.target_numpy
        rig, faces = self.rig, self.rig.faces
        metrics = {
            "iou_before": iou_before,
            "iou_after": silhouette_iou(after.alpha, target),
            "sil_loss_before": sil_before,
            "sil_loss_after": float(self.weights.silhouette * np.mean((after.alpha - target) ** 2)),
            "iterations": iterations,
            "seconds": seconds,
            "seconds_per_iteration": seconds / max(iterations, 1),
            "device": str(self.device.alias),
            "control": self.control,
            "kind": rig.kind,
            "coordinates": rig.coordinates,
            "table_precision": self.table_precision,
            "cuda_graph": bool(self.cuda_graph),
            "n_gaussians": len(rig.splats),
            "n_gaussians_deformed": len(deformed),
            "cage_vertices": int(len(rig.rest_vertices)),
            "cage_faces": int(len(faces)),
            "flipped_cage_faces": int(count_flipped_faces(rig.rest_vertices, faces, cage_vertices)),
            "cage_self_intersections": int(Cage(cage_vertices, faces).validate().self_intersections),
            "needle_splats": int(report.num_needles),
            "inverted_splats": int(report.num_inverted),
            "splats_outside_cage": int(report.binding.num_outside + report.binding.num_near),
            "outside_fraction": float(report.binding.outside_fraction),
            "splats_static": int(report.binding.num_static),
            "splats_in_band": int(report.binding.num_band),
            "needle_guard_clamped": int(report.num_anisotropy_clamped),
            "pinned_cage_vertices": int(len(self.pinned)),
            "proxy_splats": 0 if self.proxy is None else self.proxy.num_splats,
            "proxy_rest_iou": None if self.proxy is None else self.proxy.rest_iou,
            "proxy_inflation": None if self.proxy is None else self.proxy.inflation,
        }
        tangle = tangle_summary(
            rig.rest_vertices, faces, cage_vertices, num_inverted=report.num_inverted, num_splats=len(deformed)
        )
        history = (self._history.numpy() if history is None else history)[:, :iterations].copy()
        return OptimizationResult(
            splats=deformed,
            rest_cage_vertices=rig.rest_vertices,
            cage_vertices=cage_vertices,
            faces=faces,
            before=before,
            after=after,
            metrics=metrics,
            loss_history=history[0],
            silhouette_loss_history=history[1],
            iou_history=history[2],
        ), tangle
