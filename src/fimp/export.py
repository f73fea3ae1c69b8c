"""Export a FIMP model to ONNX or TorchScript, check the export, and run it with ONNX Runtime.

The exported graph takes the model's batch as plain tensors (``EXPORT_INPUTS``, the fields of
:class:`fimp.data.features.Batch` that the network reads) with dynamic numbers of scenes B,
agents N and lane segments L, and returns ``EXPORT_OUTPUTS`` (``loc``, ``scale``, ``prob``,
``pred_error`` and, for top-k matching, ``topk_index``). docs/deploy.md lists them with shapes.

Both formats are produced by tracing (``torch.jit.trace``; ONNX through the TorchScript-based
``torch.onnx.export(..., dynamo=False)``: the torch.export-based exporter refuses the model's
data-dependent shapes, the number of real agents and of lanes near them). Tracing records one
path through the Python code, so the model keeps the sizes that depend on the scene as tensors
while it is traced (``torch.jit.is_tracing()``): the number of gathered lanes per agent
(``LaneEncoder.forward``; one masked lane when there is none) and the number of future
partners ``k = min(top_k, N - 1)`` (``FutureMatching.forward``).

:func:`check_export` runs the exported file and PyTorch on the same scenes and reports the
largest difference of the predicted positions in metres; :func:`export_model` fails when it
exceeds the tolerance (1e-3 m by default).
"""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fimp.data.features import Batch, collate, scene_to_features
from fimp.data.scene import Scene

__all__ = [
    "EXPORT_FORMATS",
    "EXPORT_INPUTS",
    "EXPORT_OUTPUTS",
    "ExportError",
    "ExportableFIMP",
    "OnnxRuntimeModel",
    "TorchScriptModel",
    "batch_to_inputs",
    "check_export",
    "compile_backend",
    "export_model",
    "load_exported",
    "require_onnxruntime",
]

EXPORT_FORMATS = ("onnx", "torchscript")

#: (name, dtype, shape) of the exported graph's inputs; T_h = num_history of the model.
#: ONNX drops inputs the configuration does not read (``agent_type`` without
#: ``agent_type_embedding``); ``OnnxRuntimeModel`` feeds only what the session lists.
EXPORT_INPUTS: tuple[tuple[str, str, tuple[Any, ...]], ...] = (
    ("agent_mask", "bool", ("B", "N")),
    ("agent_type", "int64", ("B", "N")),
    ("hist_disp", "float32", ("B", "N", "T_h", 2)),
    ("hist_mask", "bool", ("B", "N", "T_h")),
    ("pos", "float32", ("B", "N", 2)),
    ("heading", "float32", ("B", "N")),
    ("ref_index", "int64", ("B",)),
    ("lane_mask", "bool", ("B", "L")),
    ("lane_start", "float32", ("B", "L", 2)),
    ("lane_end", "float32", ("B", "L", 2)),
    ("lane_attr", "int64", ("B", "L", 4)),
)
INPUT_NAMES = tuple(n for n, _, _ in EXPORT_INPUTS)

#: (name, dtype, shape) of the outputs; topk_index only for ``affinity`` / ``nearest`` matching
EXPORT_OUTPUTS: tuple[tuple[str, str, tuple[Any, ...]], ...] = (
    ("loc", "float32", ("B", "N", "M", "T", 2)),
    ("scale", "float32", ("B", "N", "M", "T", 2)),
    ("prob", "float32", ("B", "N", "M")),
    ("pred_error", "float32", ("B", "N", "M")),
    ("topk_index", "int64", ("B", "M", "Z", "N", "K")),
)

#: the default ONNX opset (scaled_dot_product_attention needs >= 14)
DEFAULT_OPSET = 17


class ExportError(RuntimeError):
    """An export that cannot be produced or failed its own check; the message says why."""


def _uses_topk(cfg: Any) -> bool:
    return bool(cfg.uses_future_agent_agent and cfg.matching in ("affinity", "nearest"))


def output_names(cfg: Any) -> list[str]:
    """Output names of the exported graph for a model config."""
    names = [n for n, _, _ in EXPORT_OUTPUTS]
    return names if _uses_topk(cfg) else names[:-1]


class ExportableFIMP(nn.Module):
    """FIMP on plain tensors: ``forward(*EXPORT_INPUTS) -> (loc, scale, prob, pred_error[, topk_index])``.

    Builds a :class:`Batch` from the tensors and runs the unchanged ``FIMP.forward``, so the
    exported graph is the model's own code path.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.cfg = model.cfg

    def forward(
        self,
        agent_mask: torch.Tensor,
        agent_type: torch.Tensor,
        hist_disp: torch.Tensor,
        hist_mask: torch.Tensor,
        pos: torch.Tensor,
        heading: torch.Tensor,
        ref_index: torch.Tensor,
        lane_mask: torch.Tensor,
        lane_start: torch.Tensor,
        lane_end: torch.Tensor,
        lane_attr: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        b, n = agent_mask.shape
        # fields the forward pass does not read get cheap placeholders of the right shape
        fut = hist_disp.new_zeros(b, n, self.cfg.num_future, 2)
        no = torch.zeros_like(agent_mask)
        batch = Batch(
            scene_id=[""], source=[""], city=[""], track_id=[[]],
            agent_mask=agent_mask, agent_type=agent_type, hist_disp=hist_disp, hist_mask=hist_mask,
            hist_pos=hist_disp, hist_pos_mask=hist_mask, pos=pos, heading=heading,
            fut=fut, fut_mask=fut[..., 0] > 0, predict_mask=no, scored_mask=no,
            focal_index=ref_index, ref_index=ref_index, av_index=ref_index,
            lane_mask=lane_mask, lane_start=lane_start, lane_end=lane_end, lane_attr=lane_attr,
            origin=pos.new_zeros(b, 2), rotation=pos.new_zeros(b),
        )  # fmt: skip
        out = self.model(batch)
        res = [out.loc, out.scale, out.prob, out.pred_error]
        if _uses_topk(self.cfg):
            res.append(out.topk_index)
        return tuple(res)


def batch_to_inputs(batch: Batch) -> dict[str, torch.Tensor]:
    """The exported graph's inputs (``EXPORT_INPUTS``) of a collated batch."""
    return {name: getattr(batch, name) for name in INPUT_NAMES}


def _example_batch(cfg: Any) -> Batch:
    """A scene with enough agents and lanes that every branch of the model is traced."""
    from fimp.data.synthetic import make_synthetic_scene

    scene = make_synthetic_scene(
        num_agents=max(12, cfg.top_k + 2), num_lanes=120, num_history=cfg.num_history,
        num_future=cfg.num_future, seed=0,
    )  # fmt: skip
    return collate([scene_to_features(scene)])


def require_onnxruntime():
    """Import onnxruntime or fail with the install hint."""
    try:
        import onnxruntime
    except ImportError:
        raise ExportError(
            "the onnxruntime backend needs the optional packages onnx and onnxruntime: pip install 'fimp[export]'"
        ) from None
    return onnxruntime


def _trace(model: nn.Module, fmt: str, opset: int) -> bytes:
    """Trace ``ExportableFIMP(model)`` into ONNX or TorchScript bytes, on the model's device
    (a traced graph keeps the device it was traced on)."""
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    cfg = getattr(model, "cfg", None)
    if cfg is None or not hasattr(cfg, "num_history"):
        raise ExportError(f"only FIMP models can be exported (got {type(model).__name__} without a FIMPConfig)")
    if model.training:
        raise ExportError("the model is in training mode (dropout would be traced): call model.eval() first")
    wrapper = ExportableFIMP(model).eval()
    dev = next(model.parameters()).device
    example = tuple(batch_to_inputs(_example_batch(cfg).to(dev)).values())
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # tracing warns about every Python int it freezes; the ones left are config constants
        warnings.simplefilter("ignore")
        if fmt == "onnx":
            try:
                import onnx  # noqa: F401  (torch.onnx needs it to serialise)
            except ImportError:
                raise ExportError("ONNX export needs the optional package onnx: pip install 'fimp[export]'") from None
            if opset < 14:
                raise ExportError(f"opset {opset} is too old: attention (scaled_dot_product_attention) needs opset >= 14")
            dims = {"B": "scenes", "N": "agents", "L": "lanes", "K": "partners"}
            dyn = {name: {k: dims[s] for k, s in enumerate(shape) if s in dims} for name, _, shape in EXPORT_INPUTS}
            outs = output_names(cfg)
            for name, _, shape in EXPORT_OUTPUTS:
                if name in outs:
                    dyn[name] = {k: dims[s] for k, s in enumerate(shape) if s in dims}
            try:
                torch.onnx.export(
                    wrapper, example, buf, input_names=list(INPUT_NAMES), output_names=outs,
                    dynamic_axes=dyn, opset_version=opset, dynamo=False,
                )  # fmt: skip
            except Exception as e:  # exporter errors are long; keep the first line
                raise ExportError(f"ONNX export failed: {_first_line(e)}") from None
        else:
            try:
                traced = torch.jit.trace(wrapper, example, check_trace=False)
            except Exception as e:
                raise ExportError(f"TorchScript trace failed: {_first_line(e)}") from None
            torch.jit.save(traced, buf)
    return buf.getvalue()


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


class OnnxRuntimeModel:
    """An exported ONNX graph behind the model's call signature: ``model(batch) -> FIMPOutput``.

    ``source`` is an ``.onnx`` path or the serialised bytes. ``threads`` sets ONNX Runtime's
    intra-op threads (default: torch's current number, so ``--threads`` means the same for
    both backends). Only ``loc``, ``scale``, ``prob``, ``pred_error`` and ``topk_index`` are
    filled (no ``match_mask`` / ``affinity``).
    """

    backend = "onnxruntime"

    def __init__(self, source: str | Path | bytes, cfg: Any, threads: int | None = None) -> None:
        ort = require_onnxruntime()
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads or torch.get_num_threads())
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        src = source if isinstance(source, bytes) else str(source)
        self.session = ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
        self.cfg = cfg
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def eval(self) -> OnnxRuntimeModel:
        return self

    def to(self, device: str | torch.device) -> OnnxRuntimeModel:
        if torch.device(device).type != "cpu":
            raise ExportError(f"the onnxruntime backend runs on the CPU only (asked for device {device})")
        return self

    def run_inputs(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Raw session run on ``EXPORT_INPUTS`` tensors/arrays -> {output name: array}."""
        feed = {k: np.ascontiguousarray(inputs[k].cpu().numpy() if torch.is_tensor(inputs[k]) else inputs[k])
                for k in self.input_names}
        return dict(zip(self.output_names, self.session.run(self.output_names, feed), strict=True))

    def __call__(self, batch: Batch):
        return _as_output(self.run_inputs(batch_to_inputs(batch)))


class TorchScriptModel:
    """A traced TorchScript file behind the model's call signature (``model(batch) -> FIMPOutput``)."""

    backend = "torchscript"

    def __init__(self, source: str | Path | bytes, cfg: Any, device: str | torch.device = "cpu") -> None:
        f = io.BytesIO(source) if isinstance(source, bytes) else str(source)
        self.device = torch.device(device)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 marks torch.jit deprecated
            self.module = torch.jit.load(f, map_location=self.device).eval()
        self.cfg = cfg
        self.output_names = output_names(cfg)

    def eval(self) -> TorchScriptModel:
        return self

    def to(self, device: str | torch.device) -> TorchScriptModel:
        self.device = torch.device(device)
        self.module = self.module.to(self.device)
        return self

    def run_tensors(self, inputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """Outputs as tensors on this model's device."""
        args = [torch.as_tensor(inputs[k]).to(self.device) for k in INPUT_NAMES]
        with torch.no_grad():
            outs = self.module(*args)
        return dict(zip(self.output_names, outs, strict=True))

    def run_inputs(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        return {k: v.cpu().numpy() for k, v in self.run_tensors(inputs).items()}

    def __call__(self, batch: Batch):
        return _as_output(self.run_tensors(batch_to_inputs(batch)))


def _as_output(res: dict[str, Any]):
    from fimp.model import FIMPOutput

    def t(x: Any) -> torch.Tensor:
        return x if torch.is_tensor(x) else torch.from_numpy(x)

    return FIMPOutput(
        loc=t(res["loc"]), scale=t(res["scale"]), pred_error=t(res["pred_error"]), prob=t(res["prob"]),
        topk_index=t(res["topk_index"]) if "topk_index" in res else None,
    )  # fmt: skip


def compile_backend(model: nn.Module, backend: str, device: str | torch.device = "cpu", threads: int | None = None):
    """Trace ``model`` for an inference backend (``torchscript`` / ``onnxruntime``) and return a
    callable ``batch -> FIMPOutput`` (unchecked; :func:`export_model` is the checked path)."""
    if backend == "onnxruntime":
        require_onnxruntime()
        if torch.device(device).type != "cpu":
            raise ExportError(f"the onnxruntime backend runs on the CPU only (asked for device {device})")
        return OnnxRuntimeModel(_trace(model.eval(), "onnx", DEFAULT_OPSET), model.cfg, threads)
    if backend == "torchscript":
        # traced on the device it will run on (untested on CUDA here: the dev machines have no GPU)
        model = model.eval().to(device)
        return TorchScriptModel(_trace(model, "torchscript", DEFAULT_OPSET), model.cfg, device)
    raise ExportError(f"unknown backend {backend!r}; choose torchscript or onnxruntime")


def load_exported(path: str | Path, cfg: Any, fmt: str | None = None, threads: int | None = None):
    """Open an exported file (format from the suffix unless given) as a callable model."""
    path = Path(path)
    fmt = fmt or ("onnx" if path.suffix == ".onnx" else "torchscript")
    if not path.is_file():
        raise ExportError(f"exported model {path} does not exist")
    return OnnxRuntimeModel(path, cfg, threads) if fmt == "onnx" else TorchScriptModel(path, cfg)


@dataclass
class CheckResult:
    """Parity of an exported model with PyTorch (see :func:`check_export`)."""

    max_abs_diff_m: float
    max_abs_diff_scale: float
    max_abs_diff_prob: float
    topk_mismatch_fraction: float
    num_scenes: int
    num_agents: int
    sizes: list[tuple[int, int]]  # (agents, lane segments) of each checked scene
    sources: list[str]

    def to_dict(self) -> dict[str, Any]:
        return {
            "max_abs_diff_m": self.max_abs_diff_m,
            "max_abs_diff_scale": self.max_abs_diff_scale,
            "max_abs_diff_prob": self.max_abs_diff_prob,
            "topk_mismatch_fraction": self.topk_mismatch_fraction,
            "num_scenes": self.num_scenes,
            "num_agents": self.num_agents,
            "sizes": [list(s) for s in self.sizes],
            "sources": sorted(set(self.sources)),
        }


def check_scenes(cfg: Any, scenes: Iterable[Scene] = (), seed: int = 0) -> list[Scene]:
    """The scenes an export is checked on: ``scenes`` (real ones) plus synthetic scenes at the
    model's horizons covering the edge sizes: 1 agent, 0 lanes, fewer agents than top_k, and
    an Argoverse-sized scene."""
    from fimp.data.synthetic import make_synthetic_scene

    out = list(scenes)
    for k, (na, nl) in enumerate([(1, 0), (1, 30), (3, 0), (max(3, cfg.top_k // 2), 80), (30, 400)]):
        out.append(
            make_synthetic_scene(
                num_agents=na, num_lanes=nl, num_history=cfg.num_history, num_future=cfg.num_future,
                seed=seed + 100 + k, scene_id=f"synthetic-{na}-agents-{nl}-lanes",
            )  # fmt: skip
        )
    return out


#: the AV2 sample scenario next to a development checkout (``<repo>/../shared/data/argoverse2``)
AV2_SAMPLE_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "argoverse2"


def load_check_scenes(paths: Sequence[str | Path], num_history: int, num_future: int, limit: int = 8) -> list[Scene]:
    """Real scenes to check an export on: from prepared cache folders (the first ``limit``
    scenes of each), AV2 scenario folders, or folders of AV2 scenario folders.

    Raises:
        ExportError: a path that is none of these, or scenes with other horizons than the model.
    """
    from fimp.data.cache import MANIFEST, CacheError, SceneCache

    out: list[Scene] = []
    for p in map(Path, paths):
        if (p / MANIFEST).is_file():
            try:
                cache = SceneCache(p)
                scenes = [cache[i] for i in range(min(limit, len(cache)))]
            except CacheError as e:
                raise ExportError(f"--check-data {p}: {e}") from None
        elif p.is_dir() and (any(p.glob("scenario_*.parquet")) or any(p.glob("*/scenario_*.parquet"))):
            from fimp.data.argoverse2 import load_scenario

            dirs = [p] if any(p.glob("scenario_*.parquet")) else sorted(d.parent for d in p.glob("*/scenario_*.parquet"))
            try:
                scenes = [load_scenario(d) for d in dirs[:limit]]
            except Exception as e:  # DataFileError names the file
                raise ExportError(f"--check-data {p}: {_first_line(e)}") from None
        else:
            raise ExportError(
                f"--check-data {p} is neither a prepared fimp cache (no manifest.json) nor an Argoverse 2 scenario folder"
            )
        for sc in scenes:
            if (sc.num_history, sc.num_future) != (num_history, num_future):
                raise ExportError(
                    f"--check-data {p}: scene {sc.scene_id} has {sc.num_history} history / {sc.num_future} future steps, "
                    f"the model {num_history} / {num_future}"
                )
        out.extend(scenes)
    return out


def default_check_data(cfg: Any) -> list[Path]:
    """Real scenes used when none are given: the AV2 sample for AV2-horizon models, if present."""
    from fimp.data.argoverse2 import NUM_FUTURE, NUM_HISTORY

    if (cfg.num_history, cfg.num_future) == (NUM_HISTORY, NUM_FUTURE) and AV2_SAMPLE_DIR.is_dir():
        return [AV2_SAMPLE_DIR]
    return []


def check_export(exported: Any, model: nn.Module, scenes: Sequence[Scene]) -> CheckResult:
    """Run ``exported`` (an :class:`OnnxRuntimeModel` / :class:`TorchScriptModel`) and the PyTorch
    ``model`` on each scene (batch 1) and compare.

    ``max_abs_diff_m`` is the largest difference of any predicted position coordinate of a real
    agent, in metres (agent frame; the world transform is a rigid motion).
    """
    dm = ds = dp = 0.0
    mism, total, agents = 0, 0, 0
    sizes, sources = [], []
    model = model.eval()
    for scene in scenes:
        batch = collate([scene_to_features(scene)])
        with torch.no_grad():
            ref = model(batch)
        got = exported(batch)
        n = int(batch.agent_mask.sum())
        if got.loc.shape != ref.loc.shape:
            raise ExportError(f"scene {scene.scene_id}: exported loc has shape {tuple(got.loc.shape)}, "
                              f"PyTorch {tuple(ref.loc.shape)}")
        am = batch.agent_mask[0]
        dm = max(dm, float((got.loc[0][am] - ref.loc[0][am]).abs().max()))
        ds = max(ds, float((got.scale[0][am] - ref.scale[0][am]).abs().max()))
        dp = max(dp, float((got.prob[0][am] - ref.prob[0][am]).abs().max()))
        if ref.topk_index is not None and got.topk_index is not None:
            kk = ref.topk_index.shape[-1]
            g, r = got.topk_index[..., :kk], ref.topk_index
            # compare partner *sets* (the order of equal scores is not defined)
            g_sorted = g.sort(-1).values[:, :, :, :n]
            r_sorted = r.sort(-1).values[:, :, :, :n]
            mism += int((g_sorted != r_sorted).any(-1).sum())
            total += int(np.prod(r_sorted.shape[:-1]))
            if got.topk_index.shape[-1] > kk and bool((got.topk_index[..., kk:][:, :, :, :n] != -1).any()):
                mism += 1
        agents += n
        sizes.append((n, int(batch.lane_mask.sum())))
        sources.append(scene.source)
    if not math.isfinite(dm):
        dm = float("inf")
    return CheckResult(dm, ds, dp, mism / total if total else 0.0, len(sizes), agents, sizes, sources)


def export_model(
    model: nn.Module,
    fmt: str,
    out: str | Path,
    scenes: Iterable[Scene] = (),
    tolerance_m: float = 1e-3,
    opset: int = DEFAULT_OPSET,
    threads: int | None = None,
) -> dict[str, Any]:
    """Export ``model`` to ``out`` and check it against PyTorch (see :func:`check_export`).

    Args:
        scenes: real scenes to check on, in addition to synthetic edge-size scenes.
        tolerance_m: the largest allowed position difference; the export fails above it (the
            file is not written).
    Returns:
        the JSON-able report: format, file, sizes, parity numbers, inputs and outputs.
    Raises:
        ExportError: unsupported model/format, a failed trace, or the parity check failed.
    """
    out = Path(out)
    model = model.eval()
    cfg = getattr(model, "cfg", None)
    data = _trace(model, fmt, opset)
    exported = OnnxRuntimeModel(data, cfg, threads) if fmt == "onnx" else TorchScriptModel(data, cfg)
    checked = check_scenes(cfg, scenes)
    res = check_export(exported, model, checked)
    report = {
        "format": fmt,
        "out": str(out),
        "bytes": len(data),
        "opset": opset if fmt == "onnx" else None,
        "tolerance_m": tolerance_m,
        **res.to_dict(),
        "inputs": [{"name": n, "dtype": d, "shape": list(s)} for n, d, s in EXPORT_INPUTS
                   if fmt != "onnx" or n in exported.input_names],
        "outputs": [{"name": n, "dtype": d, "shape": list(s)} for n, d, s in EXPORT_OUTPUTS if n in output_names(cfg)],
        "model_config": cfg.to_dict(),
        "torch_version": torch.__version__,
    }
    if not res.max_abs_diff_m <= tolerance_m:
        raise ExportError(
            f"exported {fmt} model differs from PyTorch by {res.max_abs_diff_m:.3g} m "
            f"(> tolerance {tolerance_m:g} m) on {res.num_scenes} scenes; not written"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    return report
