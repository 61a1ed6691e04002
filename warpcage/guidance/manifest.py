"""The model-directory contract: ``manifest.json`` beside the ONNX graphs it names.

A guidance model directory holds ONNX graphs (one per role) and a ``manifest.json`` that says what each is::

    {
      "format": "warpcage-guidance/1",
      "kind": "zero123" | "controlnet_img2img",
      "resolution": [H, W],                         # pixel size the VAE/UNet run at
      "latent": {"channels": 4, "downsampling": 8, "scaling_factor": 0.18215},
      "schedule": {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
                   "beta_schedule": "scaled_linear", "steps_offset": 1, "set_alpha_to_one": false},
      "prediction_type": "epsilon" | "v_prediction" | "sample",
      "graphs": {"<role>": {"file": "unet/model.onnx",
                            "inputs":  {"<name>": {"shape": ["batch", 4, "h", "w"], "dtype": "float32"}},
                            "outputs": {"<name>": {"shape": [...], "dtype": "float32"}}}},
      "conditioning": {...}                         # kind-specific, see below
    }

Shapes list ints (fixed) or strings (symbolic dims). dtypes: float32, float16, float64, int64, int32.

Roles and their fixed tensor names (optimum's ONNX export names where optimum exports the model):

=================  ====================================================  ==============================
role               inputs                                                outputs
=================  ====================================================  ==============================
vae_encoder        ``sample`` [B,3,H,W] in [−1,1]                         ``latent_parameters`` [B,2C,h,w]
                                                                         (mean ‖ logvar) or [B,C,h,w]
vae_decoder        ``latent_sample`` [B,C,h,w] (unscaled)                 ``sample`` [B,3|4,H,W] in [−1,1]
unet               ``sample``, ``timestep``, ``encoder_hidden_states``    ``out_sample`` [B,C,h,w]
                   (+ ``text_embeds``, ``time_ids`` for SDXL; +
                   ``controlnet_cond`` [B,3,H,W] in [0,1] and optional
                   ``conditioning_scale`` when ControlNet is fused; + the
                   residual inputs named like the ControlNet's outputs
                   when it is separate)
controlnet         ``sample``, ``timestep``, ``encoder_hidden_states``,   residuals, each also an input
                   ``controlnet_cond`` (+ ``conditioning_scale``,         of the unet with the same name
                   ``text_embeds``, ``time_ids``)
image_encoder      ``pixel_values`` [B,3,S,S] CLIP-normalised             ``image_embeds`` [B,D] or [B,1,D]
camera_projection  ``clip_and_pose`` [B,1,D+4]                            ``encoder_hidden_states`` [B,1,D′]
text_encoder(_2)   ``input_ids`` [B,L] int                                named in ``conditioning.text``
=================  ====================================================  ==============================

``conditioning`` for ``kind = "zero123"`` (graphs vae_encoder, vae_decoder, unet, image_encoder and, when
``camera_projection`` is ``"graph"``, camera_projection)::

    {"camera_projection": "graph" | "fused",      # fused: the unet takes [B,1,D+4] itself
     "image_size": 224, "image_mean": [3 floats], "image_std": [3 floats],   # CLIP preprocessing
     "fov_degrees": 49.1, "radius_scale": 1.0, "azimuth_sign": 1}

``conditioning`` for ``kind = "controlnet_img2img"`` (graphs vae_encoder, vae_decoder, unet, and controlnet
when separate)::

    {"controlnet": "fused" | "separate",
     "control_image": "mask" | "inverted_mask" | "outline",
     "text": {"embeddings": "prompt_embeds.npz"}                 # or:
     "text": {"encoders": [{"graph": "text_encoder", "hidden_output": "hidden_states.11"},
                           {"graph": "text_encoder_2", "hidden_output": "hidden_states.31",
                            "pooled_output": "text_embeds"}],
              "prompt_token_ids": [[...77 ints...]], "negative_token_ids": [[...]]}}

``docs/GUIDANCE.md`` shows complete manifests for SDXL + ControlNet and Zero123-XL.

Every file a manifest names (``graphs.<role>.file``, ``conditioning.text.embeddings``) resolves relative to the
model folder and must stay inside it, confined or not: an absolute name, or one that climbs out with ``..`` or
through a symlink, is a :class:`~warpcage.errors.ConfinementError` naming the manifest and the entry. The
manifest is read within ``LIMITS.max_text_bytes`` / ``max_nesting_depth``; ``resolution`` is bounded by
``LIMITS.max_image_side`` / ``max_image_pixels`` and ``schedule.num_train_timesteps`` by
``LIMITS.max_schedule_steps`` (:data:`warpcage.limits.LIMITS`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from typing import Any, Literal

from ..confine import resolve_relative_entry
from ..errors import ModelError, WarpcageError
from ..json_io import read_json, short_value
from ..limits import LIMITS, check_limit
from .schedule import BETA_SCHEDULES, PREDICTION_TYPES, NoiseSchedule, PredictionType

__all__ = [
    "MANIFEST_FORMAT",
    "MANIFEST_NAME",
    "ROLE_CONTRACTS",
    "ControlNetConditioning",
    "GraphSpec",
    "LatentSpec",
    "ModelManifest",
    "TensorSpec",
    "TextEncoderSpec",
    "Zero123Conditioning",
    "load_manifest",
]

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "warpcage-guidance/1"
ModelKind = Literal["zero123", "controlnet_img2img"]
DTYPES = ("float32", "float16", "float64", "int64", "int32")
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

#: role → (required input names, required output names, optional input names).
ROLE_CONTRACTS: dict[str, tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "vae_encoder": (("sample",), ("latent_parameters",), ()),
    "vae_decoder": (("latent_sample",), ("sample",), ()),
    "unet": (
        ("sample", "timestep", "encoder_hidden_states"),
        ("out_sample",),
        ("text_embeds", "time_ids", "controlnet_cond", "conditioning_scale"),
    ),
    "controlnet": (
        ("sample", "timestep", "encoder_hidden_states", "controlnet_cond"),
        (),
        ("conditioning_scale", "text_embeds", "time_ids"),
    ),
    "image_encoder": (("pixel_values",), ("image_embeds",), ()),
    "camera_projection": (("clip_and_pose",), ("encoder_hidden_states",), ()),
    "text_encoder": (("input_ids",), (), ()),
    "text_encoder_2": (("input_ids",), (), ()),
}


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One graph input or output.

    Attributes:
        name: Tensor name in the ONNX graph.
        shape: Dims: int (fixed) or str (symbolic, any size).
        dtype: numpy dtype name (``float32``, ``float16``, ``float64``, ``int64``, ``int32``).
    """

    name: str
    shape: tuple[int | str, ...]
    dtype: str


@dataclasses.dataclass(frozen=True)
class GraphSpec:
    """One ONNX graph of the model directory.

    Attributes:
        role: What the graph does (a key of :data:`ROLE_CONTRACTS`).
        path: Absolute path of the ``.onnx`` file.
        inputs: Declared inputs by name.
        outputs: Declared outputs by name.
    """

    role: str
    path: pathlib.Path
    inputs: dict[str, TensorSpec]
    outputs: dict[str, TensorSpec]


@dataclasses.dataclass(frozen=True)
class LatentSpec:
    """The VAE latent space.

    Attributes:
        channels: C, latent channels (4 for SD 1.x/2.x/XL and Zero123).
        downsampling: Pixel size / latent size (8).
        scaling_factor: Multiplies the VAE latent before diffusion (0.18215 SD/Zero123, 0.13025 SDXL).
    """

    channels: int
    downsampling: int
    scaling_factor: float


@dataclasses.dataclass(frozen=True)
class Zero123Conditioning:
    """How Zero123 is conditioned (see the module docstring)."""

    camera_projection: Literal["graph", "fused"] = "graph"
    image_size: int = 224
    image_mean: tuple[float, float, float] = CLIP_MEAN
    image_std: tuple[float, float, float] = CLIP_STD
    fov_degrees: float = 49.1
    radius_scale: float = 1.0
    azimuth_sign: int = 1


@dataclasses.dataclass(frozen=True)
class TextEncoderSpec:
    """A text-encoder graph and which of its outputs to use.

    Attributes:
        graph: Role name of the graph (``text_encoder`` or ``text_encoder_2``).
        hidden_output: Output with the per-token hidden states [B, L, D] (SDXL: the penultimate layer).
        pooled_output: Output with the pooled embedding [B, P] (SDXL's ``text_embeds``), or None.
    """

    graph: str
    hidden_output: str
    pooled_output: str | None = None


@dataclasses.dataclass(frozen=True)
class ControlNetConditioning:
    """How the ControlNet img2img pipeline is conditioned (see the module docstring)."""

    controlnet: Literal["fused", "separate"] = "fused"
    control_image: Literal["mask", "inverted_mask", "outline"] = "mask"
    text_embeddings: pathlib.Path | None = None
    text_encoders: tuple[TextEncoderSpec, ...] = ()
    prompt_token_ids: tuple[tuple[int, ...], ...] = ()
    negative_token_ids: tuple[tuple[int, ...], ...] = ()


@dataclasses.dataclass(frozen=True)
class ModelManifest:
    """A validated ``manifest.json`` (graph files exist; signatures are checked when sessions load).

    Attributes:
        path: The manifest file.
        directory: The model directory.
        kind: ``"zero123"`` or ``"controlnet_img2img"``.
        resolution: (H, W) pixels the models run at.
        latent: Latent space description.
        schedule: Training noise schedule.
        prediction_type: What the UNet predicts.
        graphs: Graph specs by role.
        conditioning: :class:`Zero123Conditioning` or :class:`ControlNetConditioning`.
    """

    path: pathlib.Path
    directory: pathlib.Path
    kind: ModelKind
    resolution: tuple[int, int]
    latent: LatentSpec
    schedule: NoiseSchedule
    prediction_type: PredictionType
    graphs: dict[str, GraphSpec]
    conditioning: Zero123Conditioning | ControlNetConditioning

    @property
    def latent_resolution(self) -> tuple[int, int]:
        """(h, w) of the latents."""
        return self.resolution[0] // self.latent.downsampling, self.resolution[1] // self.latent.downsampling


# ---------------------------------------------------------------------------------------------- parsing
_MAX_INT = 2**31 - 1  # largest integer a manifest field may hold (dims, token ids, counts)
_SCHEDULE_DEFAULTS = {field.name: field.default for field in dataclasses.fields(NoiseSchedule)}


class _Reader:
    """Typed access to a JSON object with errors that name the manifest and the key path."""

    def __init__(self, path: pathlib.Path):
        self.path = path

    def fail(self, message: str):
        raise ModelError(message, path=self.path)

    def obj(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            self.fail(f"{where} must be a JSON object, got {type(value).__name__}")
        return value

    def get(self, obj: dict, key: str, where: str, default: Any = dataclasses.MISSING) -> Any:
        if key in obj:
            return obj[key]
        if default is dataclasses.MISSING:
            self.fail(f"{where} is missing key {key!r}")
        return default

    def integer(self, value: Any, where: str, minimum: int | None = None, maximum: int = _MAX_INT) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(f"{where} must be an integer, got {short_value(value)}")
        if minimum is not None and value < minimum:
            self.fail(f"{where} must be >= {minimum}, got {short_value(value)}")
        if value > maximum:
            self.fail(f"{where} must be <= {maximum}, got {short_value(value)}")
        return value

    def number(self, value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(f"{where} must be a finite number, got {short_value(value)}")
        return float(value)

    def boolean(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            self.fail(f"{where} must be true or false, got {short_value(value)}")
        return value

    def choice(self, value: Any, where: str, choices: tuple) -> Any:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool) or value not in choices:
            self.fail(f"{where} must be one of {list(choices)}, got {short_value(value)}")
        return value

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value:
            self.fail(f"{where} must be a non-empty string, got {short_value(value)}")
        return value

    def file(self, value: Any, where: str, directory: pathlib.Path) -> pathlib.Path:
        """A file named in the manifest, resolved inside the model folder (always: see the module docstring)."""
        name = self.string(value, where)
        try:
            os.fsencode(name)
        except UnicodeEncodeError:
            self.fail(f"{where} is not a valid file name (unencodable characters)")
        if "\x00" in name:
            self.fail(f"{where} is not a valid file name (it holds a NUL character)")
        return pathlib.Path(resolve_relative_entry(name, self.path, directory, what=where))

    def triple(self, value: Any, where: str) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(f"{where} must be a list of 3 numbers, got {short_value(value)}")
        return tuple(self.number(v, where) for v in value)  # type: ignore[return-value]

    def token_ids(self, value: Any, where: str) -> tuple[tuple[int, ...], ...]:
        if not isinstance(value, list) or not value or not all(isinstance(row, list) and row for row in value):
            self.fail(f"{where} must be a non-empty list of non-empty lists of token ids")
        if len({len(row) for row in value}) != 1:
            self.fail(f"{where}: every row must have the same length")
        return tuple(tuple(self.integer(v, where, 0) for v in row) for row in value)


def _tensor_specs(reader: _Reader, value: Any, where: str) -> dict[str, TensorSpec]:
    specs = {}
    for name, entry in reader.obj(value, where).items():
        entry = reader.obj(entry, f"{where}.{name}")
        shape = reader.get(entry, "shape", f"{where}.{name}")
        if not isinstance(shape, list):
            reader.fail(f"{where}.{name}.shape must be a list of ints and strings, got {short_value(shape)}")
        for dim in shape:
            if isinstance(dim, bool) or not (
                (isinstance(dim, int) and 0 <= dim <= _MAX_INT) or (isinstance(dim, str) and dim)
            ):
                reader.fail(
                    f"{where}.{name}.shape has an invalid dim {short_value(dim)} (use a non-negative int or a name)"
                )
        dtype = reader.choice(reader.get(entry, "dtype", f"{where}.{name}"), f"{where}.{name}.dtype", DTYPES)
        specs[name] = TensorSpec(name, tuple(shape), dtype)
    return specs


def _graph_spec(reader: _Reader, directory: pathlib.Path, role: str, value: Any) -> GraphSpec:
    where = f"graphs.{role}"
    if role not in ROLE_CONTRACTS:
        reader.fail(f"{where}: unknown graph role {role!r} (known: {', '.join(sorted(ROLE_CONTRACTS))})")
    entry = reader.obj(value, where)
    path = reader.file(reader.get(entry, "file", where), f"{where}.file", directory)
    inputs = _tensor_specs(reader, reader.get(entry, "inputs", where), f"{where}.inputs")
    outputs = _tensor_specs(reader, reader.get(entry, "outputs", where), f"{where}.outputs")
    required_in, required_out, optional_in = ROLE_CONTRACTS[role]
    missing = [n for n in required_in if n not in inputs]
    if missing:
        reader.fail(f"{where}.inputs must declare {', '.join(missing)} (the {role} contract)")
    missing = [n for n in required_out if n not in outputs]
    if missing:
        reader.fail(f"{where}.outputs must declare {', '.join(missing)} (the {role} contract)")
    if role not in ("unet",):  # the unet may also take ControlNet residuals; checked against the controlnet
        extra = [n for n in inputs if n not in required_in + optional_in]
        if extra:
            reader.fail(
                f"{where}.inputs declares {', '.join(extra)}, which warpcage cannot feed to a {role} "
                f"(it feeds {', '.join(required_in + optional_in)})"
            )
    if not path.is_file():
        raise ModelError(f"graph file of role {role!r} (listed in {reader.path}) does not exist", path=path)
    return GraphSpec(role, path, inputs, outputs)


def _zero123_conditioning(reader: _Reader, value: Any) -> Zero123Conditioning:
    c = reader.obj(value, "conditioning")
    d = Zero123Conditioning()
    result = Zero123Conditioning(
        camera_projection=reader.choice(
            c.get("camera_projection", d.camera_projection), "conditioning.camera_projection", ("graph", "fused")
        ),
        image_size=reader.integer(
            c.get("image_size", d.image_size), "conditioning.image_size", 1, LIMITS.max_image_side
        ),
        image_mean=reader.triple(c.get("image_mean", list(d.image_mean)), "conditioning.image_mean"),
        image_std=reader.triple(c.get("image_std", list(d.image_std)), "conditioning.image_std"),
        fov_degrees=reader.number(c.get("fov_degrees", d.fov_degrees), "conditioning.fov_degrees"),
        radius_scale=reader.number(c.get("radius_scale", d.radius_scale), "conditioning.radius_scale"),
        azimuth_sign=reader.choice(c.get("azimuth_sign", d.azimuth_sign), "conditioning.azimuth_sign", (1, -1)),
    )
    if min(result.image_std) <= 0:
        reader.fail("conditioning.image_std must be positive")
    if not 0.0 < result.fov_degrees < 180.0:
        reader.fail(f"conditioning.fov_degrees must be in (0, 180), got {result.fov_degrees}")
    return result


def _controlnet_conditioning(reader: _Reader, directory: pathlib.Path, value: Any) -> ControlNetConditioning:
    c = reader.obj(value, "conditioning")
    d = ControlNetConditioning()
    controlnet = reader.choice(c.get("controlnet", d.controlnet), "conditioning.controlnet", ("fused", "separate"))
    control_image = reader.choice(
        c.get("control_image", d.control_image), "conditioning.control_image", ("mask", "inverted_mask", "outline")
    )
    text = reader.obj(c.get("text", {}), "conditioning.text")
    embeddings = None
    if "embeddings" in text:
        embeddings = reader.file(text["embeddings"], "conditioning.text.embeddings", directory)
        if not embeddings.is_file():
            raise ModelError(f"prompt embeddings file (listed in {reader.path}) does not exist", path=embeddings)
    encoders = []
    encoder_list = text.get("encoders", [])
    if not isinstance(encoder_list, list):
        reader.fail(f"conditioning.text.encoders must be a list, got {short_value(encoder_list)}")
    for k, entry in enumerate(encoder_list):
        where = f"conditioning.text.encoders[{k}]"
        entry = reader.obj(entry, where)
        graph = reader.choice(reader.get(entry, "graph", where), f"{where}.graph", ("text_encoder", "text_encoder_2"))
        pooled = entry.get("pooled_output")
        encoders.append(
            TextEncoderSpec(
                graph,
                reader.string(reader.get(entry, "hidden_output", where), f"{where}.hidden_output"),
                None if pooled is None else reader.string(pooled, f"{where}.pooled_output"),
            )
        )
    prompt_ids: tuple = ()
    negative_ids: tuple = ()
    if encoders:
        prompt_ids = reader.token_ids(
            reader.get(text, "prompt_token_ids", "conditioning.text"), "conditioning.text.prompt_token_ids"
        )
        if "negative_token_ids" in text:
            negative_ids = reader.token_ids(text["negative_token_ids"], "conditioning.text.negative_token_ids")
    return ControlNetConditioning(controlnet, control_image, embeddings, tuple(encoders), prompt_ids, negative_ids)


def _check_channels(
    reader: _Reader, graphs: dict[str, GraphSpec], kind: str, latent: LatentSpec, resolution: tuple[int, int]
) -> None:
    """Cross-check fixed channel and spatial dims of the declared shapes against the latent description."""
    c = latent.channels
    latent_resolution = (resolution[0] // latent.downsampling, resolution[1] // latent.downsampling)

    def dim(role: str, tensor: str, side: str, axis: int):
        spec = getattr(graphs[role], side).get(tensor)
        if spec is None or len(spec.shape) <= axis:
            return None
        value = spec.shape[axis]
        return value if isinstance(value, int) else None

    checks = [
        ("vae_encoder", "sample", "inputs", (3,)),
        ("vae_encoder", "latent_parameters", "outputs", (c, 2 * c)),
        ("vae_decoder", "latent_sample", "inputs", (c,)),
        ("vae_decoder", "sample", "outputs", (3, 4)),
        ("unet", "sample", "inputs", (2 * c,) if kind == "zero123" else (c,)),
        ("unet", "out_sample", "outputs", (c,)),
    ]
    spatial = [("vae_encoder", "sample", "inputs", resolution), ("vae_decoder", "sample", "outputs", resolution)]
    spatial += [
        (role, tensor, side, latent_resolution)
        for role, tensor, side, _ in checks
        if (role, tensor) not in (("vae_encoder", "sample"), ("vae_decoder", "sample"))
    ]
    for role, tensor, side, size in spatial:
        shape = getattr(graphs[role], side)[tensor].shape
        for axis, want in ((2, size[0]), (3, size[1])):
            if len(shape) == 4 and isinstance(shape[axis], int) and shape[axis] != want:
                reader.fail(
                    f"graphs.{role}.{side}.{tensor} has size {shape[axis]} on axis {axis}, but resolution "
                    f"{list(resolution)} / downsampling {latent.downsampling} needs {want}"
                )
    for role, tensor, side, allowed in checks:
        spec = getattr(graphs[role], side)[tensor]
        if len(spec.shape) != 4:
            reader.fail(f"graphs.{role}.{side}.{tensor} must be 4-D [B, C, H, W], got shape {list(spec.shape)}")
        value = dim(role, tensor, side, 1)
        if value is not None and value not in allowed:
            reader.fail(
                f"graphs.{role}.{side}.{tensor} has {value} channels, expected "
                f"{' or '.join(map(str, allowed))} (latent channels {c}, kind {kind})"
            )


def load_manifest(model_dir: str | os.PathLike) -> ModelManifest:
    """Read and validate ``model_dir/manifest.json`` (schema, graph files present, channel counts).

    The ONNX signatures are checked against it by :func:`warpcage.guidance.models.load_models`.

    Raises:
        ModelError: naming the manifest (or the missing file) and what is wrong.
    """
    directory = pathlib.Path(model_dir).expanduser().resolve()
    if not directory.is_dir():
        raise ModelError("model directory does not exist", path=directory)
    path = directory / MANIFEST_NAME
    if not path.exists():
        raise ModelError(f"no {MANIFEST_NAME} in the model directory", path=path)
    data = read_json(path, what="manifest", error=ModelError)
    reader = _Reader(path)
    data = reader.obj(data, "the manifest")
    fmt = reader.get(data, "format", "the manifest")
    if fmt != MANIFEST_FORMAT:
        reader.fail(f"format must be {MANIFEST_FORMAT!r}, got {fmt!r}")
    kind = reader.choice(reader.get(data, "kind", "the manifest"), "kind", ("zero123", "controlnet_img2img"))
    resolution = reader.get(data, "resolution", "the manifest")
    if not isinstance(resolution, list) or len(resolution) != 2:
        reader.fail(f"resolution must be [H, W], got {resolution!r}")
    resolution = (reader.integer(resolution[0], "resolution[0]", 1), reader.integer(resolution[1], "resolution[1]", 1))
    for axis, side in enumerate(resolution):
        check_limit(side, "max_image_side", f"resolution[{axis}] in pixels", path=path)
    check_limit(resolution[0] * resolution[1], "max_image_pixels", "resolution pixels (H x W)", path=path)

    lat = reader.obj(reader.get(data, "latent", "the manifest"), "latent")
    latent = LatentSpec(
        reader.integer(reader.get(lat, "channels", "latent"), "latent.channels", 1, 4096),
        reader.integer(reader.get(lat, "downsampling", "latent"), "latent.downsampling", 1),
        reader.number(reader.get(lat, "scaling_factor", "latent"), "latent.scaling_factor"),
    )
    if latent.scaling_factor <= 0:
        reader.fail(f"latent.scaling_factor must be positive, got {latent.scaling_factor}")
    if resolution[0] % latent.downsampling or resolution[1] % latent.downsampling:
        reader.fail(f"resolution {list(resolution)} is not a multiple of latent.downsampling {latent.downsampling}")

    sch = reader.obj(reader.get(data, "schedule", "the manifest"), "schedule")
    defaults = _SCHEDULE_DEFAULTS
    try:
        schedule = NoiseSchedule(
            num_train_timesteps=reader.integer(
                reader.get(sch, "num_train_timesteps", "schedule"), "schedule.num_train_timesteps", 2, 2**62
            ),
            beta_start=reader.number(reader.get(sch, "beta_start", "schedule"), "schedule.beta_start"),
            beta_end=reader.number(reader.get(sch, "beta_end", "schedule"), "schedule.beta_end"),
            beta_schedule=reader.choice(
                reader.get(sch, "beta_schedule", "schedule"), "schedule.beta_schedule", BETA_SCHEDULES
            ),
            steps_offset=reader.integer(sch.get("steps_offset", defaults["steps_offset"]), "schedule.steps_offset", 0),
            set_alpha_to_one=reader.boolean(
                sch.get("set_alpha_to_one", defaults["set_alpha_to_one"]), "schedule.set_alpha_to_one"
            ),
        )
    except WarpcageError as exc:
        if exc.path is None:
            raise type(exc)(f"schedule: {exc.reason}", path=path) from None
        raise
    prediction_type = reader.choice(
        reader.get(data, "prediction_type", "the manifest"), "prediction_type", PREDICTION_TYPES
    )

    graphs_obj = reader.obj(reader.get(data, "graphs", "the manifest"), "graphs")
    graphs = {role: _graph_spec(reader, directory, role, value) for role, value in graphs_obj.items()}
    cond_value = data.get("conditioning", {})
    conditioning: Zero123Conditioning | ControlNetConditioning
    if kind == "zero123":
        conditioning = _zero123_conditioning(reader, cond_value)
        required = ["vae_encoder", "vae_decoder", "unet", "image_encoder"]
        if conditioning.camera_projection == "graph":
            required.append("camera_projection")
    else:
        conditioning = _controlnet_conditioning(reader, directory, cond_value)
        required = ["vae_encoder", "vae_decoder", "unet"] + [e.graph for e in conditioning.text_encoders]
        if conditioning.controlnet == "separate":
            required.append("controlnet")
    missing = [role for role in required if role not in graphs]
    if missing:
        reader.fail(f"a {kind} model needs graph(s) {', '.join(missing)} under 'graphs'")
    if isinstance(conditioning, ControlNetConditioning):  # kind == "controlnet_img2img"
        for encoder in conditioning.text_encoders:
            for name in (encoder.hidden_output, encoder.pooled_output):
                if name is not None and name not in graphs[encoder.graph].outputs:
                    reader.fail(
                        f"conditioning.text uses output {name!r} of graphs.{encoder.graph}, "
                        "which its outputs do not declare"
                    )
    _check_channels(reader, graphs, kind, latent, resolution)
    _check_unet_inputs(reader, graphs, kind, conditioning)
    return ModelManifest(path, directory, kind, resolution, latent, schedule, prediction_type, graphs, conditioning)


def _check_unet_inputs(reader: _Reader, graphs: dict[str, GraphSpec], kind: str, conditioning) -> None:
    """The unet's inputs beyond the contract must be ones the pipeline feeds."""
    unet = graphs["unet"]
    required_in, _, optional_in = ROLE_CONTRACTS["unet"]
    residuals: tuple[str, ...] = ()
    if kind == "controlnet_img2img" and conditioning.controlnet == "separate":
        residuals = tuple(graphs["controlnet"].outputs)
        if not residuals:
            reader.fail("graphs.controlnet.outputs must declare the residual outputs fed to the unet")
        missing = [name for name in residuals if name not in unet.inputs]
        if missing:
            reader.fail(
                f"controlnet output(s) {', '.join(missing)} are not inputs of the unet (residuals are passed by name)"
            )
        if "controlnet_cond" in unet.inputs:
            reader.fail("graphs.unet takes controlnet_cond but conditioning.controlnet is 'separate'")
    elif kind == "controlnet_img2img" and "controlnet_cond" not in unet.inputs:
        reader.fail("conditioning.controlnet is 'fused' but graphs.unet has no controlnet_cond input")
    allowed = required_in + residuals + (optional_in if kind == "controlnet_img2img" else ())
    extra = [name for name in unet.inputs if name not in allowed]
    if extra:
        reader.fail(f"graphs.unet.inputs declares {', '.join(extra)}, which warpcage cannot feed to a {kind} unet")
