"""The files a deformation run leaves behind: scenes, cages, renders, overlay, loss plot, metrics, USD stage.

``write_deformation_outputs`` is what ``warpcage deform`` and ``warpcage demo`` call. The folder is written all
or nothing (:class:`~warpcage.atomic_file.OutputFolder`): after a failure or a kill it holds the previous run's
files, never a mix of two runs.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Mapping, Sequence

import numpy as np

from .atomic_file import OutputFolder, atomic_output, atomic_output_path
from .cage import Cage
from .camera import Camera
from .formats import format_for
from .images import write_png
from .optimize import OptimizationResult
from .sketch import mask_outline_loops

__all__ = ["write_deformation_outputs", "overlay_image", "write_loss_plot", "OUTPUT_FILES", "OPTIONAL_OUTPUT_FILES"]

#: Files :func:`write_deformation_outputs` writes into its folder, with what each holds.
OUTPUT_FILES = {
    "deformed.ply": "the deformed splats (INRIA 3DGS PLY, SH rotated)",
    "deformed.usda": "OpenUSD stage: deformed splats, rest and deformed cages (guides), the sketch camera",
    "cage_rest.obj": "the rest cage",
    "cage_deformed.obj": "the optimised cage (same vertex order as cage_rest.obj)",
    "before.png": "render of the rest splats from the sketch camera",
    "after.png": "render of the deformed splats from the sketch camera",
    "target.png": "the target silhouette (coverage mask)",
    "overlay.png": "target outline (blue) over before | after, silhouette mismatch in red",
    "loss.png": "loss and IoU per iteration",
    "metrics.json": "IoU and silhouette loss before/after, timings, cage and splat quality counts",
}

#: Files a run writes only in some configurations; an earlier run's copy is removed when this run has none.
OPTIONAL_OUTPUT_FILES = {
    "reference.png": "the diffusion reference image whose silhouette became the target (--reference-model)",
}


def _draw_outline(rgb: np.ndarray, loops: Sequence[np.ndarray], color: tuple[int, int, int]) -> np.ndarray:
    from PIL import Image, ImageDraw

    image = Image.fromarray(rgb)
    draw = ImageDraw.Draw(image)
    for loop in loops:
        if len(loop) >= 2:
            points = [tuple(p) for p in np.asarray(loop, dtype=np.float64)]
            draw.line(points + [points[0]], fill=color, width=max(1, rgb.shape[0] // 256))
    return np.asarray(image)


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def overlay_image(
    before_rgb: np.ndarray, before_alpha: np.ndarray, after_rgb: np.ndarray, after_alpha: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """Side-by-side before | after renders with the target outline drawn over both.

    Pixels where the rendered silhouette (alpha > 0.5) and the target disagree are tinted red.

    Args:
        before_rgb: Rest render, (H, W, 3) float in [0, 1].
        before_alpha: Rest coverage, (H, W).
        after_rgb: Deformed render, (H, W, 3).
        after_alpha: Deformed coverage, (H, W).
        target: Target silhouette, (H, W) in [0, 1].

    Returns:
        (H, 2W, 3) float image in [0, 1].
    """
    loops = mask_outline_loops(np.asarray(target, dtype=np.float64), 0.5)
    panels = []
    for rgb, alpha in ((before_rgb, before_alpha), (after_rgb, after_alpha)):
        img = np.asarray(rgb, dtype=np.float64).copy()
        mismatch = (np.asarray(alpha) > 0.5) != (np.asarray(target) > 0.5)
        img[mismatch] = 0.5 * img[mismatch] + 0.5 * np.array([1.0, 0.1, 0.1])
        panels.append(_draw_outline(_to_uint8(img), loops, (40, 120, 255)))
    return np.concatenate(panels, axis=1).astype(np.float64) / 255.0


def write_loss_plot(result: OptimizationResult, path: str | os.PathLike) -> None:
    """Plot total loss, silhouette term (log scale) and IoU per iteration into a PNG, atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax_loss = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    it = np.arange(1, len(result.loss_history) + 1)
    ax_loss.semilogy(it, np.maximum(result.loss_history, 1e-12), label="total loss", color="tab:blue")
    ax_loss.semilogy(
        it, np.maximum(result.silhouette_loss_history, 1e-12), label="silhouette term", color="tab:cyan", linestyle="--"
    )
    ax_loss.set_xlabel("iteration")
    ax_loss.set_ylabel("loss")
    ax_iou = ax_loss.twinx()
    ax_iou.plot(it, result.iou_history, color="tab:orange", label="IoU")
    ax_iou.set_ylabel("silhouette IoU")
    ax_iou.set_ylim(min(0.5, float(result.iou_history.min(initial=1.0))), 1.0)
    lines = ax_loss.get_legend_handles_labels()
    lines2 = ax_iou.get_legend_handles_labels()
    ax_loss.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="center right")
    ax_loss.set_title(
        f"{result.metrics['control']}: IoU {result.metrics['iou_before']:.3f} → {result.metrics['iou_after']:.3f}"
    )
    fig.tight_layout()
    with atomic_output_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def write_deformation_outputs(
    out_dir: str | os.PathLike,
    result: OptimizationResult,
    camera: Camera,
    target: np.ndarray,
    *,
    usd: bool = True,
    up: str = "y",
    extra_files: Mapping[str, Callable[[str], None]] | None = None,
    extra_metrics: Mapping[str, object] | None = None,
) -> dict[str, str]:
    """Write every file of :data:`OUTPUT_FILES` into ``out_dir``, all or nothing, and return their paths.

    Every file is first written into a hidden staging folder inside ``out_dir``; only when all are written do
    they move into place together (see :class:`~warpcage.atomic_file.OutputFolder`). Files of an earlier run
    that this run does not write (:data:`OPTIONAL_OUTPUT_FILES`, ``extra_files`` names) are removed.

    Args:
        out_dir: Output folder (created if missing).
        result: The optimisation result (its splats, cages, renders, histories and metrics are written; nothing
            is rendered or moved to the device here).
        camera: The sketch camera (written into the USD stage).
        target: Target silhouette, (H, W) in [0, 1].
        usd: Also write ``deformed.usda`` (needs usd-core).
        up: The scene's up axis for the USD stage (``x`` … ``-z``; see
            :func:`warpcage.usd_io.stage.create_usd_stage`).
        extra_files: More files of the run, name → a function that writes that file at the path it is given
            (e.g. ``{"reference.png": lambda p: write_png(image, p)}``).
        extra_metrics: More entries for ``metrics.json``.

    Returns:
        Output name → final path, for every file written.

    Raises:
        OutputError: the folder cannot be written (nothing in it has changed then).
    """
    from .scene_io import write_ply

    extra_files = dict(extra_files or {})
    managed = [*OUTPUT_FILES, *OPTIONAL_OUTPUT_FILES, *extra_files]
    names = [n for n in OUTPUT_FILES if usd or n != "deformed.usda"] + list(extra_files)
    with OutputFolder(out_dir, managed) as folder:
        path = {name: folder.path(name) for name in names}
        write_ply(result.splats, path["deformed.ply"])
        rest_cage = Cage(result.rest_cage_vertices, result.faces)
        deformed_cage = Cage(result.cage_vertices, result.faces)
        rest_cage.save(path["cage_rest.obj"])
        deformed_cage.save(path["cage_deformed.obj"])
        before, after = result.before, result.after
        write_png(before.rgb, path["before.png"])
        write_png(after.rgb, path["after.png"])
        write_png(target, path["target.png"])
        write_png(overlay_image(before.rgb, before.alpha, after.rgb, after.alpha, target), path["overlay.png"])
        write_loss_plot(result, path["loss.png"])
        metrics = {**result.metrics, **(extra_metrics or {})}
        with atomic_output(path["metrics.json"], "w") as handle:
            json.dump({k: (v.item() if isinstance(v, np.generic) else v) for k, v in metrics.items()}, handle, indent=2)
            handle.write("\n")
        if usd:
            format_for(path["deformed.usda"], needs="write_deformation_stage")(
                path["deformed.usda"],
                splats=result.splats,
                cages={"CageRest": rest_cage, "CageDeformed": deformed_cage},
                cameras={"SketchCamera": camera},
                up=up,
            )
        for name, write in extra_files.items():
            write(path[name])
    return {name: folder.final_path(name) for name in names}
