"""Tiny "oracle" guidance model directories built with ``onnx.helper``: exact, weight-free stand-ins.

They honour the same manifest contract and tensor names as real exports, so the loading, signature checks
and pipelines run unchanged, and their outputs are known in closed form:

* VAE encoder: f×f average pooling, then the linear colour map A (C × 3) on the [−1, 1] image: mean = A·x̄,
  logvar = 0 (``latent_parameters`` = mean ‖ logvar). Decoder: A⁺ (its pseudo-inverse), then nearest
  upsampling. So decode(encode(x)) is the f×f block average of x (exactly, A⁺A = I).
* UNet: its clean-latent prediction x̂0 is known and its output is the ε / v / x0 that corresponds to it at the
  given (z_t, t): ε̂ = (z_t − √ᾱ_t·x̂0)/√(1 − ᾱ_t), v̂ = √ᾱ_t ε̂ − √(1 − ᾱ_t) x̂0. For Zero123,
  x̂0 = k·c + g·c_concat, with k = 1 when the cross-attention conditioning is non-zero (0 for the zero
  unconditional branch), c the scaled latent of the constant colour ``clean_color`` and c_concat the
  concatenated reference latent. For ControlNet img2img, x̂0 = scale·A·(1 + 2(q − 1)·m̄) with m̄ the f×f block
  average of the control image's first channel: a white image with the control mask painted in colour q.
* Zero123 image encoder: global average colour → linear map to D dims; camera projection: the identity on
  [clip, pose] (so the conditioning can be read back); text encoder: token id / 1000 times a fixed vector.

Needs the ``onnx`` package (a test extra of warpcage).
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Literal, Sequence

import numpy as np

from ..errors import ModelError
from .manifest import MANIFEST_FORMAT, MANIFEST_NAME
from .schedule import NoiseSchedule

__all__ = ["ORACLE_COLOR_MAP", "oracle_clean_latent", "write_oracle_model"]

#: The oracle VAE's colour map A (C = 4 × 3): R, G, B and their mean.
ORACLE_COLOR_MAP = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1 / 3, 1 / 3, 1 / 3]])
_OPSET = 17


def _onnx():
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:  # pragma: no cover - onnx is a test dependency
        raise ModelError("building oracle models needs the 'onnx' package (pip install onnx)") from None
    return onnx, helper, TensorProto, numpy_helper


def oracle_clean_latent(color: Sequence[float], scaling_factor: float) -> np.ndarray:
    """The scaled latent (C,) that the oracle VAE decodes to the constant RGB ``color`` in [0, 1]."""
    return scaling_factor * ORACLE_COLOR_MAP @ (2.0 * np.asarray(color, dtype=np.float64) - 1.0)


class _Graph:
    """Collects nodes, initializers and value infos of one graph."""

    def __init__(self):
        self.onnx, self.helper, self.T, self.numpy_helper = _onnx()
        self.nodes, self.inits, self.inputs, self.outputs = [], [], [], []
        self.count = 0

    def const(self, value, dtype=np.float32) -> str:
        name = f"c{len(self.inits)}"
        self.inits.append(self.numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, kind: str, inputs: Sequence[str], **attrs) -> str:
        self.count += 1
        name = f"t{self.count}"
        self.nodes.append(self.helper.make_node(kind, list(inputs), [name], **attrs))
        return name

    def output(self, source: str, name: str, shape, dtype: str = "float32") -> None:
        self.nodes.append(self.helper.make_node("Identity", [source], [name]))
        self.outputs.append(self.helper.make_tensor_value_info(name, self._type(dtype), list(shape)))

    def input(self, name: str, shape, dtype: str = "float32") -> str:
        self.inputs.append(self.helper.make_tensor_value_info(name, self._type(dtype), list(shape)))
        return name

    def _type(self, dtype: str):
        return {"float32": self.T.FLOAT, "float16": self.T.FLOAT16, "int64": self.T.INT64, "int32": self.T.INT32}[dtype]

    def save(self, path: pathlib.Path) -> None:
        graph = self.helper.make_graph(self.nodes, path.stem, self.inputs, self.outputs, self.inits)
        model = self.helper.make_model(graph, opset_imports=[self.helper.make_opsetid("", _OPSET)])
        model.ir_version = 8
        self.onnx.checker.check_model(model)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.onnx.save(model, os.fspath(path))

    def touch(self, value: str, into: str) -> str:
        """``into`` + 0·sum(value): keeps an otherwise unused input in the computation."""
        zero = self.op(
            "Mul", [self.op("ReduceSum", [self.op("Cast", [value], to=self.T.FLOAT)], keepdims=0), self.const(0.0)]
        )
        return self.op("Add", [into, zero])


def _spec(shape, dtype="float32") -> dict:
    return {"shape": list(shape), "dtype": dtype}


def _vae(directory: pathlib.Path, c: int, f: int, res: tuple[int, int]) -> dict:
    a = ORACLE_COLOR_MAP[:c] if c <= 4 else np.vstack([ORACLE_COLOR_MAP, np.zeros((c - 4, 3))])
    h, w = res
    enc = _Graph()
    x = enc.input("sample", ["batch", 3, h, w])
    pooled = enc.op("AveragePool", [x], kernel_shape=[f, f], strides=[f, f])
    weight = np.zeros((2 * c, 3, 1, 1))
    weight[:c, :, 0, 0] = a
    enc.output(
        enc.op("Conv", [pooled, enc.const(weight), enc.const(np.zeros(2 * c))]),
        "latent_parameters",
        ["batch", 2 * c, h // f, w // f],
    )
    enc.save(directory / "vae_encoder" / "model.onnx")
    dec = _Graph()
    z = dec.input("latent_sample", ["batch", c, h // f, w // f])
    mixed = dec.op("Conv", [z, dec.const(np.linalg.pinv(a)[:, :, None, None]), dec.const(np.zeros(3))])
    up = dec.op("Resize", [mixed, "", dec.const([1.0, 1.0, f, f])], mode="nearest")
    dec.output(up, "sample", ["batch", 3, h, w])
    dec.save(directory / "vae_decoder" / "model.onnx")
    return {
        "vae_encoder": {
            "file": "vae_encoder/model.onnx",
            "inputs": {"sample": _spec(["batch", 3, h, w])},
            "outputs": {"latent_parameters": _spec(["batch", 2 * c, h // f, w // f])},
        },
        "vae_decoder": {
            "file": "vae_decoder/model.onnx",
            "inputs": {"latent_sample": _spec(["batch", c, h // f, w // f])},
            "outputs": {"sample": _spec(["batch", 3, h, w])},
        },
    }


def _prediction(
    g: _Graph, z: str, x0: str, timestep: str, timestep_dtype: str, schedule: NoiseSchedule, prediction_type: str
) -> str:
    """The model output that corresponds to clean estimate ``x0`` at (z, t)."""
    t = timestep if timestep_dtype == "int64" else g.op("Cast", [timestep], to=g.T.INT64)
    shape = g.const([-1, 1, 1, 1], np.int64)
    ab = schedule.alphas_cumprod
    a = g.op("Reshape", [g.op("Gather", [g.const(np.sqrt(ab)), t]), shape])
    s = g.op("Reshape", [g.op("Gather", [g.const(np.sqrt(1.0 - ab)), t]), shape])
    eps = g.op("Div", [g.op("Sub", [z, g.op("Mul", [a, x0])]), s])
    if prediction_type == "epsilon":
        return eps
    if prediction_type == "v_prediction":
        return g.op("Sub", [g.op("Mul", [a, eps]), g.op("Mul", [s, x0])])
    if prediction_type == "sample":
        return x0
    raise ModelError(f"unknown prediction_type {prediction_type!r}")


def write_oracle_model(
    directory: str | os.PathLike,
    *,
    kind: Literal["zero123", "controlnet_img2img"] = "zero123",
    resolution: tuple[int, int] = (32, 32),
    downsampling: int = 4,
    latent_channels: int = 4,
    scaling_factor: float = 0.18215,
    prediction_type: Literal["epsilon", "v_prediction", "sample"] = "epsilon",
    clean_color: Sequence[float] = (0.6, 0.45, 0.5),
    reference_gain: float = 0.0,
    control_color: Sequence[float] = (0.2, 0.3, 0.9),
    controlnet: Literal["fused", "separate"] = "fused",
    text: Literal["embeddings", "encoder"] = "embeddings",
    added_conditions: bool = False,
    embed_dim: int = 8,
    image_size: int = 32,
    timestep_dtype: Literal["int64", "float32"] = "int64",
    schedule: NoiseSchedule | None = None,
) -> pathlib.Path:
    """Write an oracle model directory (graphs + ``manifest.json``) and return its path.

    Args:
        directory: Folder to create (or fill).
        kind: ``"zero123"`` or ``"controlnet_img2img"``.
        resolution: Model resolution (H, W), multiples of ``downsampling``.
        downsampling: VAE pooling factor f.
        latent_channels: C (<= 4 uses rows of :data:`ORACLE_COLOR_MAP`).
        scaling_factor: Latent scaling factor written to the manifest.
        prediction_type: What the oracle UNet outputs.
        clean_color: Zero123: the constant colour x̂0 decodes to on the conditional branch.
        reference_gain: Zero123: gain g of the concatenated reference latent in x̂0.
        control_color: ControlNet: colour q painted inside the control mask.
        controlnet: ControlNet fused into the UNet, or a separate graph with a residual output.
        text: ControlNet prompt conditioning from an ``.npz`` file of embeddings or a text-encoder graph.
        added_conditions: ControlNet: the UNet also takes SDXL's ``text_embeds`` [B, 6] and ``time_ids`` [B, 6]
            (read but without effect), and the embeddings file has pooled embeddings.
        embed_dim: Width D of the conditioning embeddings.
        image_size: Zero123: CLIP image-encoder input size S.
        timestep_dtype: Element type of the UNet's ``timestep`` input.
        schedule: Noise schedule (default: SD's scaled-linear with ``set_alpha_to_one=True``, so a DDIM run
            ends exactly on x̂0).
    """
    _onnx()
    root = pathlib.Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    schedule = schedule or NoiseSchedule(set_alpha_to_one=True)
    c, f = int(latent_channels), int(downsampling)
    h, w = resolution
    lh, lw = h // f, w // f
    graphs = _vae(root, c, f, (h, w))
    a = ORACLE_COLOR_MAP[:c] if c <= 4 else np.vstack([ORACLE_COLOR_MAP, np.zeros((c - 4, 3))])
    conditioning: dict
    unet = _Graph()
    t_in = unet.input("timestep", ["batch"], timestep_dtype)
    unet_inputs = {"timestep": _spec(["batch"], timestep_dtype)}
    if kind == "zero123":
        d = embed_dim + 4
        sample = unet.input("sample", ["batch", 2 * c, lh, lw])
        hidden = unet.input("encoder_hidden_states", ["batch", 1, d])
        unet_inputs.update(sample=_spec(["batch", 2 * c, lh, lw]), encoder_hidden_states=_spec(["batch", 1, d]))
        z = unet.op("Slice", [sample, unet.const([0], np.int64), unet.const([c], np.int64), unet.const([1], np.int64)])
        ref = unet.op(
            "Slice", [sample, unet.const([c], np.int64), unet.const([2 * c], np.int64), unet.const([1], np.int64)]
        )
        k = unet.op("Sign", [unet.op("ReduceMax", [unet.op("Abs", [hidden])], axes=[1, 2], keepdims=0)])
        k = unet.op("Reshape", [k, unet.const([-1, 1, 1, 1], np.int64)])
        clean = np.zeros((1, c, 1, 1))
        if c <= 4:
            clean = oracle_clean_latent(clean_color, scaling_factor).reshape(1, c, 1, 1)
        x0 = unet.op("Add", [unet.op("Mul", [k, unet.const(clean)]), unet.op("Mul", [ref, unet.const(reference_gain)])])
        # image encoder: mean colour → D dims; camera projection: identity on [clip, pose]
        enc = _Graph()
        pix = enc.input("pixel_values", ["batch", 3, image_size, image_size])
        mean = enc.op("Flatten", [enc.op("GlobalAveragePool", [pix])], axis=1)
        proj = np.random.default_rng(7).normal(size=(3, embed_dim))
        enc.output(
            enc.op("Add", [enc.op("MatMul", [mean, enc.const(proj)]), enc.const(np.full(embed_dim, 0.1))]),
            "image_embeds",
            ["batch", embed_dim],
        )
        enc.save(root / "image_encoder" / "model.onnx")
        cam = _Graph()
        cam.output(
            cam.op("MatMul", [cam.input("clip_and_pose", ["batch", 1, d]), cam.const(np.eye(d))]),
            "encoder_hidden_states",
            ["batch", 1, d],
        )
        cam.save(root / "camera_projection" / "model.onnx")
        graphs["image_encoder"] = {
            "file": "image_encoder/model.onnx",
            "inputs": {"pixel_values": _spec(["batch", 3, image_size, image_size])},
            "outputs": {"image_embeds": _spec(["batch", embed_dim])},
        }
        graphs["camera_projection"] = {
            "file": "camera_projection/model.onnx",
            "inputs": {"clip_and_pose": _spec(["batch", 1, d])},
            "outputs": {"encoder_hidden_states": _spec(["batch", 1, d])},
        }
        conditioning = {"camera_projection": "graph", "image_size": image_size, "fov_degrees": 49.1}
    elif kind == "controlnet_img2img":
        sample = unet.input("sample", ["batch", c, lh, lw])
        hidden = unet.input("encoder_hidden_states", ["batch", 4, embed_dim])
        unet_inputs.update(sample=_spec(["batch", c, lh, lw]), encoder_hidden_states=_spec(["batch", 4, embed_dim]))
        z = sample
        q = np.asarray(control_color, dtype=np.float64)
        base = (scaling_factor * a @ np.ones(3)).reshape(1, c, 1, 1)
        gain = (scaling_factor * a @ (2.0 * (q - 1.0))).reshape(1, c, 1, 1)
        if controlnet == "fused":
            cond = unet.input("controlnet_cond", ["batch", 3, h, w])
            scale = unet.input("conditioning_scale", [], "float32")
            unet_inputs.update(controlnet_cond=_spec(["batch", 3, h, w]), conditioning_scale=_spec([]))
            first = unet.op(
                "Slice", [cond, unet.const([0], np.int64), unet.const([1], np.int64), unet.const([1], np.int64)]
            )
            m = unet.op("Mul", [unet.op("AveragePool", [first], kernel_shape=[f, f], strides=[f, f]), scale])
        else:
            m = unet.input("mid_block_res_sample", ["batch", 1, lh, lw])
            unet_inputs["mid_block_res_sample"] = _spec(["batch", 1, lh, lw])
            cn = _Graph()
            cs = cn.input("sample", ["batch", c, lh, lw])
            ct = cn.input("timestep", ["batch"], timestep_dtype)
            ch = cn.input("encoder_hidden_states", ["batch", 4, embed_dim])
            cc = cn.input("controlnet_cond", ["batch", 3, h, w])
            first = cn.op("Slice", [cc, cn.const([0], np.int64), cn.const([1], np.int64), cn.const([1], np.int64)])
            res = cn.op("AveragePool", [first], kernel_shape=[f, f], strides=[f, f])
            for unused in (cs, ct, ch):
                res = cn.touch(unused, res)
            cn.output(res, "mid_block_res_sample", ["batch", 1, lh, lw])
            cn.save(root / "controlnet" / "model.onnx")
            graphs["controlnet"] = {
                "file": "controlnet/model.onnx",
                "inputs": {
                    "sample": _spec(["batch", c, lh, lw]),
                    "timestep": _spec(["batch"], timestep_dtype),
                    "encoder_hidden_states": _spec(["batch", 4, embed_dim]),
                    "controlnet_cond": _spec(["batch", 3, h, w]),
                },
                "outputs": {"mid_block_res_sample": _spec(["batch", 1, lh, lw])},
            }
        x0 = unet.op("Add", [unet.const(base), unet.op("Mul", [m, unet.const(gain)])])
        x0 = unet.touch(hidden, x0)
        if added_conditions:
            for name in ("text_embeds", "time_ids"):
                x0 = unet.touch(unet.input(name, ["batch", 6]), x0)
                unet_inputs[name] = _spec(["batch", 6])
        text_spec: dict
        if text == "embeddings":
            rng = np.random.default_rng(3)
            arrays: dict[str, Any] = {"prompt_embeds": rng.normal(size=(1, 4, embed_dim)).astype(np.float32)}
            if added_conditions:
                arrays["pooled_prompt_embeds"] = rng.normal(size=(1, 6)).astype(np.float32)
            np.savez(root / "prompt_embeds.npz", **arrays)
            text_spec = {"embeddings": "prompt_embeds.npz"}
        else:
            te = _Graph()
            ids = te.input("input_ids", ["batch", 4], "int64")
            scaled = te.op(
                "Mul",
                [
                    te.op("Unsqueeze", [te.op("Cast", [ids], to=te.T.FLOAT), te.const([2], np.int64)]),
                    te.const(np.linspace(0.5, 1.5, embed_dim) / 1000.0),
                ],
            )
            te.output(scaled, "last_hidden_state", ["batch", 4, embed_dim])
            te.save(root / "text_encoder" / "model.onnx")
            graphs["text_encoder"] = {
                "file": "text_encoder/model.onnx",
                "inputs": {"input_ids": _spec(["batch", 4], "int64")},
                "outputs": {"last_hidden_state": _spec(["batch", 4, embed_dim])},
            }
            text_spec = {
                "encoders": [{"graph": "text_encoder", "hidden_output": "last_hidden_state"}],
                "prompt_token_ids": [[49406, 320, 1929, 49407]],
                "negative_token_ids": [[0, 0, 0, 0]],
            }
        conditioning = {"controlnet": controlnet, "control_image": "mask", "text": text_spec}
    else:
        raise ModelError(f"kind must be 'zero123' or 'controlnet_img2img', got {kind!r}")
    out = _prediction(unet, z, x0, t_in, timestep_dtype, schedule, prediction_type)
    unet.output(out, "out_sample", ["batch", c, lh, lw])
    unet.inputs.sort(key=lambda info: info.name)
    unet.save(root / "unet" / "model.onnx")
    graphs["unet"] = {
        "file": "unet/model.onnx",
        "inputs": unet_inputs,
        "outputs": {"out_sample": _spec(["batch", c, lh, lw])},
    }
    manifest = {
        "format": MANIFEST_FORMAT,
        "kind": kind,
        "resolution": [h, w],
        "latent": {"channels": c, "downsampling": f, "scaling_factor": scaling_factor},
        "schedule": {
            "num_train_timesteps": schedule.num_train_timesteps,
            "beta_start": schedule.beta_start,
            "beta_end": schedule.beta_end,
            "beta_schedule": schedule.beta_schedule,
            "steps_offset": schedule.steps_offset,
            "set_alpha_to_one": schedule.set_alpha_to_one,
        },
        "prediction_type": prediction_type,
        "graphs": graphs,
        "conditioning": conditioning,
    }
    (root / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return root
