"""Sketch-guided optimisation of the cage (paper §3.4): silhouette loss + regularisers, Adam on the device.

One iteration, every array on the device and nothing read back to the host:

    cage parameters ──CageControl──▶ V' ──CageMap──▶ μ', J ──JΣJᵀ──▶ Σ' ──rasterize──▶ alpha
    loss = α · mean_p (alpha_p − target_p)² + regularisers (+ guidance terms through ``extra_loss``)
    tape.backward(loss); Adam step on the cage parameters

The loss history and IoU are written into device arrays by kernels and read back only every
``check_every`` iterations (progress line, plateau test) and at the end.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from typing import Callable, Literal, Sequence, cast

import numpy as np
import warp as wp

from .cage import Cage
from .cage_control import CageControl, count_flipped_faces
from .camera import Camera
from .coordinates import CageMap
from .deform import NEEDLE_GROWTH, deform_covariances, deform_with_map, needle_mask, tangle_summary
from .errors import SketchError, WarpcageError, WarpcageWarning
from .kernels import adam as adam_kernels
from .kernels import losses as loss_kernels
from .kernels import njf as njf_kernels
from .rasterize import Rasterizer, render
from .sketch import silhouette_iou
from .splats import GaussianSplats
from .types import CageLike, Devicelike

__all__ = ["Adam", "Deformer", "DeformResult", "LossWeights", "count_needle_splats"]

ControlMode = Literal["dnjf", "njf", "vertices"]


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


# ---------------------------------------------------------------------------------------------- result
@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (the loss is a sum of weight × term).

    Attributes:
        silhouette: α of the paper: weight of mean_p (alpha_p − target_p)² (the paper uses 10000).
        rotation_smoothness: ``dnjf``: Σ over adjacent faces of (ℓ_e/d_e)·‖R_i − R_j‖²_F.
        stretch: ``dnjf``: area-weighted mean ‖S_i − I‖²_F.
        jacobian: ``njf``: area-weighted mean ‖M_i − J_i‖²_F.
        laplacian: every mode: area-weighted mean ‖∇(x − x_rest)‖²_F of the cage displacement (a Dirichlet
            energy; the only smoothness term of ``vertices`` mode).
    """

    silhouette: float = 10000.0
    rotation_smoothness: float = 20.0
    stretch: float = 200.0
    jacobian: float = 200.0
    laplacian: float = 200.0


@dataclasses.dataclass(frozen=True)
class DeformResult:
    """What :meth:`Deformer.run` produced.

    Attributes:
        splats: The deformed splats (exact host deformation with SH rotation), world space.
        rest_cage_vertices: Rest cage vertices (V, 3) float64.
        cage_vertices: Optimised cage vertices (V, 3) float64, same order.
        faces: Cage triangles (F, 3) int32.
        metrics: Scalar results (``iou_before``, ``iou_after``, ``sil_loss_before``, ``sil_loss_after``,
            ``iterations``, ``seconds``, ``seconds_per_iteration``, ``device``, ``mode``, ``n_gaussians``,
            ``cage_vertices``, ``cage_self_intersections``, ``flipped_cage_faces``, ``needle_splats`` (see
            :func:`count_needle_splats`), ``inverted_splats`` (det J < 0), ``needle_guard_clamped``,
            ``splats_outside_cage``, ``outside_fraction`` (opacity-weighted), ...).
        loss_history: Total loss per iteration, shape (iterations,).
        silhouette_loss_history: Weighted silhouette term per iteration, shape (iterations,).
        iou_history: Silhouette IoU (threshold 0.5) per iteration, shape (iterations,).
    """

    splats: GaussianSplats
    rest_cage_vertices: np.ndarray
    cage_vertices: np.ndarray
    faces: np.ndarray
    metrics: dict
    loss_history: np.ndarray
    silhouette_loss_history: np.ndarray
    iou_history: np.ndarray


def count_needle_splats(rest: GaussianSplats, deformed: GaussianSplats, *, growth: float = NEEDLE_GROWTH) -> int:
    """Needles the deformation created: splats whose largest/smallest scale ratio is more than ``growth``
    (default :data:`warpcage.deform.NEEDLE_GROWTH` = 3) times their own rest ratio.

    Anisotropy a splat had at rest never counts (a flat disc stays a disc, not a needle), nor do rotations or
    uniform scaling; see :func:`warpcage.deform.needle_mask`.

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
        splats: Rest splats, world space.
        cage: Rest cage (any object with ``vertices`` (V, 3) and ``faces`` (F, 3), counter-clockwise seen from
            outside) enclosing the splats.
        camera: The sketch view (OpenCV pinhole).
        target: Target silhouette coverage, shape (H, W) float in [0, 1] at the camera's resolution
            (``warpcage.sketch.load_sketch``).
        mode: Cage parametrisation: ``"dnjf"`` (decomposed NJF, the paper's method), ``"njf"`` (free per-face
            Jacobians) or ``"vertices"`` (cage vertices directly).
        kind: Cage coordinates, ``"green"`` or ``"mvc"``.
        lr: Adam learning rate (paper: 0.002). Parameters in world units (vertex offsets, the global
            translation of ``dnjf``/``njf``) use it multiplied by the cage's bounding-box diagonal.
        weights: Loss weights (:class:`LossWeights`).
        outside: Policy for splats outside the cage (see :class:`warpcage.coordinates.CageMap`); the default
            None lets stray splats (floaters an automatic cage left out) follow their nearest cage face
            rigidly, but raises :class:`~warpcage.errors.CageError` (naming the cage's file) when more than
            half of the opacity lies outside: pass ``"rigid"`` or ``"drop"`` to deform such a scene anyway.
            ``metrics["splats_outside_cage"]`` counts them.
        coordinates: Cage map mode: ``"auto"``, ``"dense"`` or ``"recompute"``.
        device: Warp device (``"cpu"``, ``"cuda:0"``); None = Warp's default device.
        extra_loss: Optional callable ``(deformer, loss)`` that adds further terms into the scalar ``loss``
            array (shape [1] float32) on the active tape each iteration (the diffusion-guidance hook).
        max_anisotropy: Needle guard of the final deformation (see :func:`warpcage.deform.deform`): bound each
            splat's max/min scale ratio to this factor over its rest ratio; None (default) leaves Σ' as is.

    :meth:`run` emits one :class:`~warpcage.errors.WarpcageWarning` when the optimised cage is tangled
    (self-intersecting, inside out, or inverting splats; :func:`warpcage.deform.tangle_summary`).
    """

    def __init__(
        self,
        splats: GaussianSplats,
        cage: CageLike,
        camera: Camera,
        target: np.ndarray,
        *,
        mode: ControlMode = "dnjf",
        kind: Literal["green", "mvc"] = "green",
        lr: float = 0.002,
        weights: LossWeights = LossWeights(),
        outside: Literal["error", "rigid", "drop"] | None = None,
        coordinates: Literal["auto", "dense", "recompute"] = "auto",
        device: Devicelike = None,
        extra_loss: Callable[["Deformer", wp.array], None] | None = None,
        max_anisotropy: float | None = None,
    ):
        if mode not in ("dnjf", "njf", "vertices"):
            raise WarpcageError(f"mode must be 'dnjf', 'njf' or 'vertices', got {mode!r}")
        splats.validate()
        target = np.asarray(target, dtype=np.float32)
        if target.shape != (camera.height, camera.width):
            raise SketchError(
                f"target silhouette has shape {target.shape}, the camera is {camera.height}x{camera.width} (H x W)"
            )
        if not np.all(np.isfinite(target)) or target.min() < 0.0 or target.max() > 1.0:
            raise SketchError("target silhouette values must be finite and in [0, 1]")
        if target.max() < 0.5:
            raise SketchError("target silhouette is empty (no pixel above 0.5)")
        self.device = wp.get_device(device)
        self.mode, self.kind, self.weights, self.camera = mode, kind, weights, camera
        self.rest_splats = splats
        self.cage = cage
        self.rest_cage_vertices = np.asarray(cage.vertices, dtype=np.float64)
        self.faces = np.asarray(cage.faces, dtype=np.int32)
        self.outside = outside
        self.extra_loss = extra_loss
        self.max_anisotropy = max_anisotropy

        # the map first: it validates the cage and names its file in errors
        self.cage_map = CageMap(
            splats.means,
            cage,
            kind=kind,
            outside=outside,
            mode=coordinates,
            device=self.device,
            weights=splats.opacities,
        )
        self.control = CageControl(self.rest_cage_vertices, self.faces, mode=mode, device=self.device)
        kept = self.cage_map.report.kept_index
        self.bound_splats = splats if len(kept) == len(splats) else splats.subset(kept)
        on_device = self.bound_splats.to_warp(self.device)
        self._rest_covariances, self._opacities, self._sh = on_device.covariances, on_device.opacities, on_device.sh
        self._sh_degree = on_device.sh_degree
        self.target = wp.array(target, dtype=wp.float32, device=self.device)

        # dnjf/njf fix each component's centroid (the Poisson gauge); a global translation restores that freedom.
        self.translation = wp.zeros(1, dtype=wp.vec3, device=self.device, requires_grad=True)
        diagonal = float(np.linalg.norm(np.ptp(self.rest_cage_vertices, axis=0)))
        self.optimizer = Adam(list(self.control.parameters), lr=lr * (diagonal if mode == "vertices" else 1.0))
        self.translation_optimizer = Adam([self.translation], lr=lr * diagonal) if mode != "vertices" else None

        # On CUDA the loop's rasterizer never synchronises (fixed pair capacity, overflow flag checked every
        # ``check_every`` iterations); size it from one counted render of the rest pose, with headroom.
        self.rasterizer = Rasterizer(sync_free=self.device.is_cuda)
        if self.device.is_cuda:
            probe = self.render_deformed(Rasterizer())
            self.rasterizer.reserve(int(1.5 * probe.num_intersections) + 4096)
        self.loss = wp.zeros(1, dtype=wp.float32, device=self.device, requires_grad=True)
        self.silhouette_loss = wp.zeros(1, dtype=wp.float32, device=self.device, requires_grad=True)
        self._counts = wp.zeros(2, dtype=wp.int32, device=self.device)
        self._iteration = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._alpha: wp.array | None = None  # the latest forward pass's alpha
        #: (means, covariances) of the iteration being recorded, for ``extra_loss`` hooks to render more views.
        self.current_deformed: tuple[wp.array, wp.array] | None = None
        self._loss_history: wp.array | None = None
        self._sil_history: wp.array | None = None
        self._iou_history: wp.array | None = None

    # ------------------------------------------------------------------------------------------ pieces
    def start_from(self, cage_vertices: np.ndarray) -> None:
        """Warm start: set the parameters so the cage starts at ``cage_vertices`` (V, 3) (e.g. the previous
        keyframe's result); the optimiser's moments are reset."""
        vertices = np.asarray(cage_vertices, dtype=np.float64)
        self.control.set_from_vertices(vertices)
        if self.translation_optimizer is not None:  # mode != "vertices"
            offset = (vertices - self.control.deformed_vertices_numpy()).mean(axis=0)
            self.translation.assign(np.array([offset], dtype=np.float32))
            self.translation_optimizer.reset()
        self.optimizer.reset()

    def deformed_cage(self) -> wp.array:
        """Deformed cage vertices of the current parameters, shape [V], vec3 (recorded on an active tape)."""
        vertices = self.control.deformed_vertices()
        if self.mode == "vertices":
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

    def deformed_gaussians(self, cage_vertices: wp.array | None = None) -> tuple[wp.array, wp.array]:
        """Deformed means μ' = f(μ) and covariances Σ' = J Σ Jᵀ of the bound splats (recorded on an active tape).

        Args:
            cage_vertices: Deformed cage, shape [V] vec3 (default: :meth:`deformed_cage` of the current parameters).

        Returns:
            (means [N] vec3, covariances [N] mat33), world space.
        """
        if cage_vertices is None:
            cage_vertices = self.deformed_cage()
        means, jacobians = self.cage_map.apply(cage_vertices)
        return means, deform_covariances(self._rest_covariances, jacobians)

    def render_deformed(
        self,
        rasterizer: Rasterizer | None = None,
        camera: Camera | None = None,
        cage_vertices: wp.array | None = None,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
        deformed: tuple[wp.array, wp.array] | None = None,
    ):
        """Deform and render the bound splats (recorded on an active tape).

        Args:
            rasterizer: Buffers to render into (default: the deformer's own, reused every iteration).
            camera: View (default: the sketch camera).
            cage_vertices: Deformed cage, shape [V] vec3 (default: :meth:`deformed_cage` of the current
                parameters); ignored when ``deformed`` is given.
            background: RGB composited behind the splats (guidance models expect white).
            deformed: (means, covariances) from :meth:`deformed_gaussians` to render again from another view
                (inside an iteration: :attr:`current_deformed`), skipping the cage map.

        Returns:
            The :class:`warpcage.rasterize.RasterOutput`. SH are not rotated here (the silhouette does not
            depend on colour); :meth:`result` rotates them exactly.
        """
        means, covariances = deformed if deformed is not None else self.deformed_gaussians(cage_vertices)
        return (rasterizer or self.rasterizer)(
            means,
            covariances,
            self._opacities,
            self._sh,
            camera or self.camera,
            sh_degree=self._sh_degree,
            background=background,
        )

    def _forward(self) -> None:
        self.loss.zero_()
        self.silhouette_loss.zero_()
        cage_vertices = self.deformed_cage()
        self.current_deformed = self.deformed_gaussians(cage_vertices)
        out = self.render_deformed(deformed=self.current_deformed)
        self._alpha = out.alpha
        wp.launch(
            loss_kernels.silhouette_loss_kernel,
            dim=out.alpha.shape,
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
        w = self.weights
        if self.mode == "dnjf":
            if w.rotation_smoothness:
                self.control.add_rotation_smoothness(self.loss, w.rotation_smoothness)
            if w.stretch:
                self.control.add_stretch_penalty(self.loss, w.stretch)
        elif self.mode == "njf" and w.jacobian:
            self.control.add_jacobian_penalty(self.loss, w.jacobian)
        if w.laplacian:
            self.control.add_laplacian_smoothness(self.loss, cage_vertices, w.laplacian)
        if self.extra_loss is not None:
            self.extra_loss(self, self.loss)

    def step(self) -> None:
        """One optimisation iteration (forward, backward, Adam, history), all on the device."""
        if self._loss_history is None:
            self._allocate_history(1)
        tape = wp.Tape()
        with tape:
            self._forward()
        tape.backward(self.loss)
        self.optimizer.step()
        if self.translation_optimizer is not None:
            self.translation_optimizer.step()
        self._counts.zero_()
        alpha = cast(wp.array, self._alpha)  # set by self._forward()
        wp.launch(
            loss_kernels.silhouette_overlap_kernel,
            dim=alpha.shape,
            inputs=[alpha, self.target, 0.5],
            outputs=[self._counts],
            device=self.device,
        )
        wp.launch(
            loss_kernels.record_history_kernel,
            dim=1,
            inputs=[self.loss, self.silhouette_loss, self._counts, self._iteration],
            outputs=[self._loss_history, self._sil_history, self._iou_history],
            device=self.device,
        )
        wp.launch(adam_kernels.increment_counter_kernel, dim=1, inputs=[self._iteration], device=self.device)
        tape.zero()

    def _allocate_history(self, iterations: int) -> tuple[wp.array, wp.array, wp.array]:
        """Fresh (loss, silhouette, IoU) history arrays of ``iterations`` entries; returned as well."""
        self._loss_history = loss_history = wp.zeros(max(iterations, 1), dtype=wp.float32, device=self.device)
        self._sil_history = sil_history = wp.zeros_like(loss_history)
        self._iou_history = iou_history = wp.zeros_like(loss_history)
        self._iteration.zero_()
        return loss_history, sil_history, iou_history

    def current_alpha(self) -> np.ndarray:
        """Rendered coverage of the current cage from the sketch camera, (H, W) float32 (synchronises)."""
        return self.render_deformed(Rasterizer()).alpha.numpy()

    # ------------------------------------------------------------------------------------------ loop
    def run(
        self,
        iterations: int = 2000,
        *,
        patience: int = 200,
        min_improvement: float = 1e-3,
        check_every: int = 25,
        progress: bool = True,
    ) -> DeformResult:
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
        """
        if iterations < 0:
            raise WarpcageError(f"iterations must be >= 0, got {iterations}")
        if check_every < 1:
            raise WarpcageError(f"check_every must be >= 1, got {check_every}")
        start = time.perf_counter()
        target = self.target.numpy()
        alpha_before = self.current_alpha()
        sil_before = float(self.weights.silhouette * np.mean((alpha_before - target) ** 2))
        iou_before = silhouette_iou(alpha_before, target)
        loss_history, _, iou_history = self._allocate_history(iterations)
        done = 0
        while done < iterations:
            self.step()
            done += 1
            if done % check_every == 0 or done == iterations:
                if self.rasterizer.overflowed():
                    self.rasterizer.reserve(int(self.rasterizer.capacity * 2))
                history = loss_history.numpy()[:done]
                if progress:
                    iou = float(iou_history.numpy()[done - 1])
                    print(
                        f"  iter {done:5d}/{iterations}  loss {history[-1]:10.4g}  IoU {iou:.4f}  "
                        f"{time.perf_counter() - start:6.1f} s",
                        file=sys.stderr,
                        flush=True,
                    )
                if patience and done > patience:
                    if history.min() > history[: done - patience].min() * (1.0 - min_improvement):
                        break
        wp.synchronize_device(self.device)
        result, tangle = self._result(done, time.perf_counter() - start, sil_before, iou_before)
        if tangle is not None:
            warnings.warn(WarpcageWarning(tangle, path=getattr(self.cage, "source_path", None)), stacklevel=2)
        return result

    def result(self, iterations: int, seconds: float, sil_before: float, iou_before: float) -> DeformResult:
        """Assemble the :class:`DeformResult` of the current cage (exact host deformation, metrics); warns
        as :meth:`run` does when the cage is tangled."""
        result, tangle = self._result(iterations, seconds, sil_before, iou_before)
        if tangle is not None:
            warnings.warn(WarpcageWarning(tangle, path=getattr(self.cage, "source_path", None)), stacklevel=2)
        return result

    def _result(
        self, iterations: int, seconds: float, sil_before: float, iou_before: float
    ) -> tuple[DeformResult, str | None]:
        cage_vertices = self.deformed_cage().numpy().astype(np.float64)
        deformed, report = deform_with_map(
            self.rest_splats, self.cage_map, cage_vertices, max_anisotropy=self.max_anisotropy
        )
        alpha_after = render(deformed, self.camera, device=self.device).alpha
        target = self.target.numpy()
        metrics = {
            "iou_before": iou_before,
            "iou_after": silhouette_iou(alpha_after, target),
            "sil_loss_before": sil_before,
            "sil_loss_after": float(self.weights.silhouette * np.mean((alpha_after - target) ** 2)),
            "iterations": iterations,
            "seconds": seconds,
            "seconds_per_iteration": seconds / max(iterations, 1),
            "device": str(self.device.alias),
            "mode": self.mode,
            "kind": self.kind,
            "coordinates": self.cage_map.mode,
            "n_gaussians": len(self.rest_splats),
            "n_gaussians_deformed": len(deformed),
            "cage_vertices": int(len(self.rest_cage_vertices)),
            "cage_faces": int(len(self.faces)),
            "flipped_cage_faces": int(count_flipped_faces(self.rest_cage_vertices, self.faces, cage_vertices)),
            "cage_self_intersections": int(Cage(cage_vertices, self.faces).validate().self_intersections),
            "needle_splats": count_needle_splats(self.bound_splats, deformed),
            "inverted_splats": int(report.num_inverted),
            "splats_outside_cage": int(report.binding.num_outside + report.binding.num_near),
            "outside_fraction": float(report.binding.outside_fraction),
            "needle_guard_clamped": int(report.num_anisotropy_clamped),
        }
        tangle = tangle_summary(
            self.rest_cage_vertices,
            self.faces,
            cage_vertices,
            num_inverted=report.num_inverted,
            num_splats=len(deformed),
        )

        def history(array: wp.array | None) -> np.ndarray:
            return np.zeros(0, np.float32) if array is None else array.numpy()[:iterations].copy()

        return DeformResult(
            splats=deformed,
            rest_cage_vertices=self.rest_cage_vertices,
            cage_vertices=cage_vertices,
            faces=self.faces,
            metrics=metrics,
            loss_history=history(self._loss_history),
            silhouette_loss_history=history(self._sil_history),
            iou_history=history(self._iou_history),
        ), tangle
