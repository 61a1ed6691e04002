"""warpcage: sketch-guided cage-based deformation of 3D Gaussian splats on NVIDIA Warp.

Pipeline, in module order: load (``scene_io``) → cage (``cage``) → coordinates (``coordinates``) → deform
(``deform``) → render (``rasterize``) → loss and optimise (``optimize``) → export (``scene_io``, ``usd_io``).

Conventions (stated once, used everywhere):

* Letters: N splats, V cage vertices, F cage faces, H×W pixels, K = (d + 1)² SH coefficients per channel.
* Quaternions are (w, x, y, z), real first, in every warpcage array and file. Warp's own ``wp.quat`` is
  (x, y, z, w); kernels convert at their boundary.
* ``GaussianSplats`` stores raw 3DGS values: ``log_scales`` (log standard deviations) and
  ``opacity_logits``; ``scales`` / ``opacities`` are the activated views. Device arrays (``SplatArrays``)
  hold activated values: covariances Σ = R diag(s²) Rᵀ and opacities in [0, 1].
* SH coefficients are raw; colour = max(Σ_k c_k Y_k(dir) + 0.5, 0) with the 3DGS real basis.
* Cameras are OpenCV pinholes: world-to-camera 4×4, x right, y down, z forward, pixel centres at +0.5.
* Cage faces are counter-clockwise seen from outside (outward normals).
* Device arguments: ``None`` means the device of the inputs (or Warp's default for host inputs).

Diffusion guidance (ControlNet reference images, Zero123 score distillation) lives in ``warpcage.guidance``;
OpenUSD exchange in ``warpcage.usd_io`` (the only module that imports ``pxr``).
"""

from .cage import Cage, CageReport
from .cage_build import build_cage, envelope_cage
from .cage_control import CageControl, PoissonSolver, face_jacobians, polar_decompose
from .camera import Camera
from .coordinates import CageCoordinates, CageMap, cage_coordinates
from .deform import DeformReport, deform
from .errors import (
    CageError,
    CameraError,
    ConfinementError,
    LimitError,
    ModelError,
    OutputError,
    SceneFormatError,
    SketchError,
    SplatDataError,
    WarpcageError,
    WarpcageWarning,
)
from .limits import LIMITS, set_limits
from .mesh_splats import demo_mesh, load_mesh, splats_from_mesh
from .optimize import Adam, Deformer, DeformResult, LossWeights
from .outputs import write_deformation_outputs
from .rasterize import Rasterizer, RasterOutput, RenderedImage, rasterize, render, save_png
from .scene_io import SceneDataWarning, load_scene, read_ply, read_splat, save_scene, write_ply, write_splat
from .sketch import load_sketch, mask_outline_loops, silhouette_iou, write_mask_png, write_outline_svg
from .splats import GaussianSplats, SplatArrays

__version__ = "0.1.0"

__all__ = [
    "Adam",
    "Cage",
    "CageControl",
    "CageCoordinates",
    "CageError",
    "CageMap",
    "CageReport",
    "Camera",
    "CameraError",
    "ConfinementError",
    "DeformReport",
    "DeformResult",
    "Deformer",
    "GaussianSplats",
    "LIMITS",
    "LimitError",
    "LossWeights",
    "ModelError",
    "OutputError",
    "PoissonSolver",
    "RasterOutput",
    "Rasterizer",
    "RenderedImage",
    "SceneDataWarning",
    "SceneFormatError",
    "SketchError",
    "SplatArrays",
    "SplatDataError",
    "WarpcageError",
    "WarpcageWarning",
    "build_cage",
    "cage_coordinates",
    "deform",
    "demo_mesh",
    "envelope_cage",
    "face_jacobians",
    "load_mesh",
    "load_scene",
    "load_sketch",
    "mask_outline_loops",
    "polar_decompose",
    "rasterize",
    "read_ply",
    "read_splat",
    "render",
    "save_png",
    "save_scene",
    "set_limits",
    "silhouette_iou",
    "splats_from_mesh",
    "write_deformation_outputs",
    "write_mask_png",
    "write_outline_svg",
    "write_ply",
    "write_splat",
]
