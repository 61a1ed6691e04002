"""onnxruntime sessions of a guidance model directory, checked against its manifest, and the VAE/UNet calls.

Sessions run on ``CUDAExecutionProvider`` when onnxruntime offers it (the ``onnxruntime-gpu`` wheel), else on
``CPUExecutionProvider``. Every graph's real input/output signature (names, element types, ranks, fixed dims) is
compared with the manifest when it loads; a mismatch raises :class:`~warpcage.errors.ModelError` naming the
``.onnx`` file. Inputs are cast to the declared dtypes (float16 graphs work); outputs come back as float32.
"""

from __future__ import annotations

import os
import time
from typing import Sequence

import numpy as np

from ..errors import ModelError
from .manifest import GraphSpec, ModelManifest, TensorSpec, load_manifest

__all__ = ["GuidanceModels", "default_providers", "describe_graph", "load_models", "open_session"]

#: Inputs whose axis 0 is the batch, in order of preference, for :meth:`GuidanceModels.run`'s chunking.
_BATCH_INPUTS = ("sample", "latent_sample", "pixel_values", "clip_and_pose", "input_ids")
_ORT_TYPES = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(int64)": "int64",
    "tensor(int32)": "int32",
}


def default_providers() -> list[str]:
    """``["CUDAExecutionProvider", "CPUExecutionProvider"]`` when CUDA is available to onnxruntime, else CPU."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    return (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in available else []) + ["CPUExecutionProvider"]


def _check_tensor(spec: TensorSpec, actual, path, side: str) -> None:
    dtype = _ORT_TYPES.get(actual.type, actual.type)
    if dtype != spec.dtype:
        raise ModelError(f"{side} {spec.name!r} has element type {dtype}, the manifest says {spec.dtype}", path=path)
    shape = list(actual.shape) if actual.shape is not None else None
    if shape is None:
        return  # the graph does not say: nothing to compare
    if len(shape) != len(spec.shape):
        raise ModelError(
            f"{side} {spec.name!r} has rank {len(shape)} (shape {shape}), the manifest says rank "
            f"{len(spec.shape)} (shape {list(spec.shape)})",
            path=path,
        )
    for axis, (got, want) in enumerate(zip(shape, spec.shape)):
        if isinstance(got, int) and isinstance(want, int) and got != want:
            raise ModelError(
                f"{side} {spec.name!r} has size {got} on axis {axis} (shape {shape}), the manifest "
                f"says {want} (shape {list(spec.shape)})",
                path=path,
            )


def describe_graph(path: str | os.PathLike, file: str | None = None) -> dict:
    """The manifest entry of an exported ONNX graph, read from its real signature (a helper for writing
    ``manifest.json``): ``{"file": ..., "inputs": {name: {"shape", "dtype"}}, "outputs": {...}}``.

    Symbolic dims keep the exporter's names; unnamed dynamic dims become ``"dim<axis>"``.

    Args:
        path: The ``.onnx`` file.
        file: The ``file`` value to write (default: ``path`` as given).
    """
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(os.fspath(path), providers=["CPUExecutionProvider"])
    except Exception as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"onnxruntime cannot load the graph: {message}", path=path) from None

    def entries(values) -> dict:
        out = {}
        for v in values:
            shape = [d if isinstance(d, int) else (d or f"dim{k}") for k, d in enumerate(v.shape or [])]
            out[v.name] = {"shape": shape, "dtype": _ORT_TYPES.get(v.type, v.type)}
        return out

    return {
        "file": os.fspath(file if file is not None else path),
        "inputs": entries(session.get_inputs()),
        "outputs": entries(session.get_outputs()),
    }


def open_session(spec: GraphSpec, providers: Sequence[str] | None = None):
    """Create an ``onnxruntime.InferenceSession`` for one graph and check its signature against ``spec``.

    Every declared input must be a graph input and every graph input must be declared (warpcage feeds exactly
    the declared ones); every declared output must be a graph output (other outputs are ignored).

    Raises:
        ModelError: the file is not a loadable ONNX model, or its signature differs from the manifest.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(
            os.fspath(spec.path), sess_options=options, providers=list(providers or default_providers())
        )
    except Exception as exc:  # onnxruntime raises its own (pybind) exception types
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"onnxruntime cannot load the {spec.role} graph: {message}", path=spec.path) from None
    actual_inputs = {i.name: i for i in session.get_inputs()}
    actual_outputs = {o.name: o for o in session.get_outputs()}
    for name, tensor in spec.inputs.items():
        if name not in actual_inputs:
            raise ModelError(
                f"the manifest declares input {name!r} but the graph's inputs are {sorted(actual_inputs)}",
                path=spec.path,
            )
        _check_tensor(tensor, actual_inputs[name], spec.path, "input")
    undeclared = sorted(set(actual_inputs) - set(spec.inputs))
    if undeclared:
        raise ModelError(
            f"graph input(s) {undeclared} are not declared in the manifest (warpcage could not feed them)",
            path=spec.path,
        )
    for name, tensor in spec.outputs.items():
        if name not in actual_outputs:
            raise ModelError(
                f"the manifest declares output {name!r} but the graph's outputs are {sorted(actual_outputs)}",
                path=spec.path,
            )
        _check_tensor(tensor, actual_outputs[name], spec.path, "output")
    return session


class GuidanceModels:
    """The loaded graphs of a model directory and the model calls shared by the pipelines.

    Use :func:`load_models` to build one. Attributes: ``manifest`` (:class:`ModelManifest`), ``sessions`` (role →
    session), ``providers`` (those the sessions were asked for), ``seconds`` (role → accumulated wall time inside
    ``session.run``, for overhead measurements).
    """

    def __init__(self, manifest: ModelManifest, sessions: dict, providers: Sequence[str]):
        self.manifest = manifest
        self.sessions = sessions
        self.providers = list(providers)
        self.seconds = {role: 0.0 for role in sessions}
        self.calls = {role: 0 for role in sessions}

    @property
    def model_seconds(self) -> float:
        """Total time spent inside onnxruntime so far, seconds."""
        return float(sum(self.seconds.values()))

    def has(self, role: str) -> bool:
        """True when the directory has a graph of ``role``."""
        return role in self.sessions

    # ------------------------------------------------------------------------------------------ raw run
    def run(
        self, role: str, feeds: dict[str, np.ndarray], outputs: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Run one graph.

        Feeds are cast to the declared dtypes. If the graph's batch axis (axis 0 of its first declared input)
        is a fixed size smaller than the fed batch, the batch is split into chunks of that size (every feed
        whose axis 0 has the batch size is split; the rest are passed whole) and the outputs concatenated.

        Args:
            role: Graph role.
            feeds: Input name → array (every declared input).
            outputs: Output names to return (default: every declared output).

        Returns:
            Output name → float32 (or integer) array.
        """
        spec = self.manifest.graphs[role]
        session = self.sessions[role]
        names = list(outputs) if outputs is not None else list(spec.outputs)
        missing = [name for name in spec.inputs if name not in feeds]
        if missing:
            raise ModelError(f"internal: no value fed for input(s) {missing}", path=spec.path)
        cast = {
            name: np.ascontiguousarray(np.asarray(feeds[name]).astype(spec.inputs[name].dtype, copy=False))
            for name in spec.inputs
        }
        first = next((spec.inputs[n] for n in _BATCH_INPUTS if n in spec.inputs), next(iter(spec.inputs.values())))
        batch = cast[first.name].shape[0] if cast[first.name].ndim else 1
        fixed = first.shape[0] if first.shape and isinstance(first.shape[0], int) else None
        chunk = fixed if fixed and fixed < batch else batch
        if batch % max(chunk, 1):
            raise ModelError(f"batch {batch} is not a multiple of the graph's fixed batch size {chunk}", path=spec.path)
        results: list[list[np.ndarray]] = [[] for _ in names]
        for start in range(0, max(batch, 1), max(chunk, 1)):
            part = {}
            for name, array in cast.items():
                split = chunk != batch and array.ndim and array.shape[0] == batch
                part[name] = array[start : start + chunk] if split else array
            began = time.perf_counter()
            try:
                values = session.run(names, part)
            except Exception as exc:
                message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise ModelError(f"onnxruntime failed running the {role} graph: {message}", path=spec.path) from None
            self.seconds[role] += time.perf_counter() - began
            self.calls[role] += 1
            for k, value in enumerate(values):
                results[k].append(value)
        out = {}
        for name, parts in zip(names, results):
            value = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)
            out[name] = value.astype(np.float32) if np.issubdtype(value.dtype, np.floating) else value
        return out

    # ------------------------------------------------------------------------------------------ VAE
    def encode(self, images: np.ndarray) -> np.ndarray:
        """VAE-encode images to *scaled* latents (the posterior mean, i.e. its mode, × ``scaling_factor``).

        Args:
            images: RGB in [0, 1], shape [B, H, W, 3] at the manifest resolution.

        Returns:
            Latents z = scaling_factor · mean, shape [B, C, h, w], float32.
        """
        return self.encode_unscaled(images) * np.float32(self.manifest.latent.scaling_factor)

    def encode_unscaled(self, images: np.ndarray) -> np.ndarray:
        """VAE posterior mean without the scaling factor (Zero123's concatenated reference latent), [B, C, h, w]."""
        x = np.asarray(images, dtype=np.float32)
        self._check_image_batch(x, "encode")
        sample = np.transpose(x, (0, 3, 1, 2)) * 2.0 - 1.0
        params = self.run("vae_encoder", {"sample": sample}, ["latent_parameters"])["latent_parameters"]
        c = self.manifest.latent.channels
        if params.shape[1] not in (c, 2 * c):
            raise ModelError(
                f"latent_parameters has {params.shape[1]} channels, expected {c} or {2 * c}",
                path=self.manifest.graphs["vae_encoder"].path,
            )
        return params[:, :c]

    def decode(self, latents: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """VAE-decode scaled latents [B, C, h, w] to images.

        Returns:
            (rgb [B, H, W, 3] in [0, 1] (clipped), alpha [B, H, W] in [0, 1] or None when the decoder gives 3
            channels), float32.
        """
        z = np.asarray(latents, dtype=np.float32) / np.float32(self.manifest.latent.scaling_factor)
        out = self.run("vae_decoder", {"latent_sample": z}, ["sample"])["sample"]
        images = np.clip((np.transpose(out, (0, 2, 3, 1)) + 1.0) * 0.5, 0.0, 1.0)
        alpha = images[..., 3] if images.shape[-1] == 4 else None
        return np.ascontiguousarray(images[..., :3]), alpha

    def _check_image_batch(self, x: np.ndarray, what: str) -> None:
        h, w = self.manifest.resolution
        if x.ndim != 4 or x.shape[1:] != (h, w, 3):
            raise ModelError(f"{what} needs images of shape [B, {h}, {w}, 3], got {list(x.shape)}")

    # ------------------------------------------------------------------------------------------ UNet
    def timestep_feed(self, role: str, timesteps: np.ndarray) -> np.ndarray:
        """Timesteps [B] shaped as the graph's ``timestep`` input declares ([B], [1] or a scalar)."""
        spec = self.manifest.graphs[role].inputs["timestep"]
        t = np.asarray(timesteps)
        if len(spec.shape) == 0:
            return t.reshape(()) if t.size == 1 else t
        return t.reshape(-1)

    def unet(
        self, sample: np.ndarray, timesteps: np.ndarray, encoder_hidden_states: np.ndarray, **extra: np.ndarray
    ) -> np.ndarray:
        """One UNet evaluation.

        Args:
            sample: UNet input [B, C_in, h, w] (noisy latents, with Zero123's reference latent concatenated).
            timesteps: Integer timesteps [B].
            encoder_hidden_states: Cross-attention conditioning [B, L, D].
            **extra: Further declared inputs (``text_embeds``, ``time_ids``, ``controlnet_cond``,
                ``conditioning_scale``, ControlNet residuals).

        Returns:
            The raw prediction ``out_sample`` [B, C, h, w], float32 (interpret with ``manifest.prediction_type``).
        """
        return self._denoiser("unet", sample, timesteps, encoder_hidden_states, extra)["out_sample"]

    def controlnet(
        self, sample: np.ndarray, timesteps: np.ndarray, encoder_hidden_states: np.ndarray, **extra: np.ndarray
    ) -> dict[str, np.ndarray]:
        """A separate ControlNet evaluation; returns its residual outputs by name (fed to :meth:`unet`)."""
        return self._denoiser("controlnet", sample, timesteps, encoder_hidden_states, extra)

    def _denoiser(self, role: str, sample, timesteps, hidden, extra) -> dict[str, np.ndarray]:
        spec = self.manifest.graphs[role]
        t = np.asarray(timesteps).reshape(-1)
        if len(spec.inputs["timestep"].shape) == 0 and len(np.unique(t)) > 1:
            # a scalar timestep input: evaluate each sample on its own
            parts = [
                self._denoiser(
                    role,
                    sample[i : i + 1],
                    t[i : i + 1],
                    hidden[i : i + 1],
                    {k: (v[i : i + 1] if np.ndim(v) and np.shape(v)[0] == len(t) else v) for k, v in extra.items()},
                )
                for i in range(len(t))
            ]
            return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
        feeds = {"sample": sample, "timestep": self.timestep_feed(role, t), "encoder_hidden_states": hidden}
        for name in spec.inputs:
            if name in feeds:
                continue
            if name not in extra:
                raise ModelError(
                    f"the {role} graph needs input {name!r}, which this pipeline does not provide", path=spec.path
                )
            feeds[name] = extra[name]
        return self.run(role, feeds)


def load_models(model_dir: str | os.PathLike, *, providers: Sequence[str] | None = None) -> GuidanceModels:
    """Load ``model_dir``: validate the manifest, open every graph and check its signature.

    Args:
        model_dir: Folder with ``manifest.json`` and the ONNX files it names.
        providers: onnxruntime execution providers (default :func:`default_providers`).

    Raises:
        ModelError: naming the manifest or the ``.onnx`` file and the mismatch.
    """
    manifest = load_manifest(model_dir)
    providers = list(providers or default_providers())
    sessions = {role: open_session(spec, providers) for role, spec in manifest.graphs.items()}
    return GuidanceModels(manifest, sessions, providers)
