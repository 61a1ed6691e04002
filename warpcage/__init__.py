"""warpcage: sketch-guided cage-based deformation of 3D Gaussian splats on NVIDIA Warp.

Pipeline, in module order: load (``scene_io``) → cage (``cage_build``, ``cage``) → bind (``rig``: the splats,
the cage map of ``coordinates`` and the Poisson factorisation, once) → deform (``deformation``) → render
(``rendering``) → loss and optimise (``optimize`` over ``cage_control``) → animate (``animation``) → export
(``outputs``, ``scene_io``, ``usd_io``)::

    splats = warpcage.load_scene("scene.ply")
    rig = warpcage.CageRig(splats, warpcage.build_cage(splats))
    result = warpcage.Deformer(rig, camera, warpcage.load_sketch("sketch.png", camera.width, camera.height)).run()

Conventions (stated once, used everywhere):

* Letters: N splats, V cage vertices, F cage faces, H×W pixels, K = (d + 1)² SH coefficients per channel.
* Quaternions are (w, x, y, z), real first, in every warpcage array and file. Warp's own ``wp.quat`` is
  (x, y, z, w); kernels convert at their boundary.
* Host and device are told apart by name: ``GaussianSplats`` and ``RenderedImage`` are numpy (host);
  ``DeviceSplats`` and ``DeviceRender`` hold Warp arrays. ``GaussianSplats`` stores raw 3DGS values
  (``log_scales``, ``opacity_logits``; ``scales`` / ``opacities`` are the activated views); ``DeviceSplats``
  hold activated values: covariances Σ = R diag(s²) Rᵀ and opacities in [0, 1].
* SH coefficients are raw; colour = max(Σ_k c_k Y_k(dir) + 0.5, 0) with the 3DGS real basis.
* Cameras are OpenCV pinholes: world-to-camera 4×4, x right, y down, z forward, pixel centres at +0.5.
* Cage faces are counter-clockwise seen from outside (outward normals).
* ``control=`` is the cage parametrisation (``"dnjf"`` | ``"njf"`` | ``"vertices"``), ``coordinates=`` how the
  cage map evaluates (``"auto"`` | ``"dense"`` | ``"recompute"``), ``outside=`` the policy for splats outside
  the cage (``"auto"`` | ``"error"`` | ``"rigid"`` | ``"drop"``), in every function, class and CLI flag.
* Device arguments: ``None`` means the device of the inputs (or Warp's default for host inputs).

Diffusion guidance (ControlNet reference images, Zero123 score distillation) lives in ``warpcage.guidance``
and plugs in as a :class:`LossTerm`; OpenUSD exchange in ``warpcage.usd_io`` (the only module that imports
``pxr``).
"""

from .cage import Cage, CageReport
from .cage_build import build_cage, envelope_cage
from .cage_control import CageControl, face_jacobians, polar_decompose
from .camera import Camera
from .coordinates import CageCoordinates, CageMap, cage_coordinates
from .deformation import DeformationReport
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
    WarpcageNotice,
    WarpcageWarning,
)
from .images import write_png
from .limits import LIMITS, set_limits
from .mesh_splats import demo_mesh, load_mesh, splats_from_mesh
from .optimize import Adam, Deformer, LossTerm, LossWeights, OptimizationResult
from .outputs import write_deformation_outputs
from .poisson import PoissonSolver
from .rendering import DeviceRender, Rasterizer, RenderedImage, rasterize, render
from .rig import CageRig, deform
from .scene_io import SceneDataWarning, load_scene, read_ply, read_splat, save_scene, write_ply, write_splat
from .sketch import load_sketch, mask_outline_loops, silhouette_iou, write_outline_svg
from .splats import DeviceSplats, GaussianSplats

__version__ = "0.1.0"

__all__ = [
    "Adam",
    "Cage",
    "CageControl",
    "CageCoordinates",
    "CageError",
    "CageMap",
    "CageReport",
    "CageRig",
    "Camera",
    "CameraError",
    "ConfinementError",
    "DeformationReport",
    "OptimizationResult",
    "Deformer",
    "GaussianSplats",
    "LIMITS",
    "LimitError",
    "LossTerm",
    "LossWeights",
    "ModelError",
    "OutputError",
    "PoissonSolver",
    "DeviceRender",
    "Rasterizer",
    "RenderedImage",
    "SceneDataWarning",
    "SceneFormatError",
    "SketchError",
    "DeviceSplats",
    "SplatDataError",
    "WarpcageError",
    "WarpcageNotice",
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
    "save_scene",
    "set_limits",
    "silhouette_iou",
    "splats_from_mesh",
    "write_deformation_outputs",
    "write_outline_svg",
    "write_png",
    "write_ply",
    "write_splat",
]
