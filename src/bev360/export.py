"""Export a trained model: ``python -m bev360.export ckpt_path=PATH format=onnx|torch_export|hf out=PATH``.

A Hydra app on ``conf/export.yaml``. The model is loaded as data (``bev360.inference.load_model``: a training
checkpoint or a pretrained folder; a crafted checkpoint, one whose stored config names an unregistered
``_target_``, is refused before anything is built or written). What is exported is the evaluation network
(:class:`EvalGraph`): ``image`` (B, 3, H, W) float32 in [0, 1], the upright frame at the model's ``image_size``
→ ``seg`` (B, 1, R, C) logits, ``center`` (B, 1, R, C) in [0, 1], ``offset`` (B, 2, R, C) (cells), with random
flips off. The coarse/fine sampler exports its dense evaluation path (every pillar, one pass).

Formats:

* ``onnx``: ``torch.onnx.export`` (the ``torch.export``-based exporter) at opset ``export.opset`` (18 by default;
  4-D ``GridSample`` needs 16 or later), input ``image``, outputs ``seg``, ``center``, ``offset``, a dynamic batch
  dimension ``batch``; the file is run in onnxruntime (``CPUExecutionProvider``).
* ``torch_export``: ``torch.export.export`` with a dynamic batch ``Dim``, saved by ``torch.export.save`` (``.pt2``)
  and loaded back with ``torch.export.load``.
* ``hf``: the portable folder of ``BEVNet.save_pretrained`` (``model.safetensors``, ``config.json``, the model card
  ``README.md`` with the run's metrics, data and command), loaded back with ``BEVNet.from_pretrained``.
  ``hub.repo_id=user/name`` also pushes it to the Hugging Face Hub, with the token ``huggingface_hub`` finds in
  the environment (``HF_TOKEN``) or its login file; a token is never read from the command line or the config.

Parity: the exported model, as reloaded from ``out``, is run on real frames at batch 1 and batch 2 (the
second proves the dynamic batch) and compared with the PyTorch network in float32. The frames are, in this
order of preference, the first two frames of the checkpoint's own data root (``data.root`` of its stored config,
read as ``Dur360BEVDataset`` reads them), the first two images of ``export.frames=DIR`` (raw dual-fisheye frames),
or two frames of the synthetic renderer at the model's input size. The largest |Δ| of each output is reported;
one above ``export.tolerance`` (1e-3) is a :class:`ParityError` naming the output, the batch, the Δ and the
tolerance, and nothing is left at ``out``.

Files are written under a temporary name beside ``out`` and moved into place only after the check passed. The
record ``<out name>.export.json`` (format, file, size, opset, the Δ per batch and output, the frames used, the
times) is written beside ``out``; a short summary is printed. Hydra writes nothing (no ``.hydra`` folder, no
log file).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from bev360.cli import hydra_command
from bev360.config import CONFIG_DIR
from bev360.errors import UserError
from bev360.inference import LoadedModel, load_model
from bev360.models.net import BEVNet
from bev360.runs import user_errors

#: ``format=`` options.
FORMATS = ("onnx", "torch_export", "hf")
#: Names of the exported graph's input and outputs (ONNX names them; the ``.pt2`` program returns them in order).
INPUT_NAME = "image"
OUTPUT_NAMES = ("seg", "center", "offset")
#: Name of the dynamic batch dimension.
BATCH_DIM = "batch"
#: Default ONNX opset (4-D GridSample needs ≥ 16).
DEFAULT_OPSET = 18
MIN_OPSET = 16
#: Default largest |Δ| allowed between the exported model and PyTorch (fp32).
DEFAULT_TOLERANCE = 1e-3
#: Batch sizes of the parity check.
PARITY_BATCHES = (1, 2)
#: Batch size of the example input the graph is traced with (not 1, which tracing would specialise).
EXAMPLE_BATCH = 2
#: Suffix of the record written beside ``out``.
RECORD_SUFFIX = ".export.json"

#: An exported model as loaded back: image (B, 3, H, W) float32 → outputs in ``OUTPUT_NAMES`` order.
Runner = Callable[[Tensor], Sequence[np.ndarray]]


class ExportError(UserError, RuntimeError):
    """An export that cannot be done as asked (bad option, unusable frames, missing token); nothing was written."""


class ParityError(ExportError):
    """The exported model's outputs differ from PyTorch's by more than the tolerance; nothing was left at ``out``."""

    def __init__(self, fmt: str, output: str, batch: int, max_abs_diff: float, tolerance: float) -> None:
        self.fmt, self.output, self.batch = fmt, output, batch
        self.max_abs_diff, self.tolerance = max_abs_diff, tolerance
        super().__init__(
            f"{fmt} export failed the parity check: max |Δ| of `{output}` at batch {batch} is "
            f"{max_abs_diff:.3g} against PyTorch fp32, above export.tolerance={tolerance:g}; the exported file "
            "was removed. Try another export.opset, or report the model config"
        )


class EvalGraph(nn.Module):
    """The evaluation network as exported: ``image`` (B, 3, H, W) in [0, 1] → (seg logits, center, offset).

    ``net`` must be deployed (``BEVNet.deploy``: evaluation mode, random flips off), so the graph is a
    deterministic function of the image. The mask is left out: in evaluation every cell is computed.
    """

    def __init__(self, net: BEVNet) -> None:
        super().__init__()
        if net.training or net.rand_flip:
            raise ValueError(
                "EvalGraph needs a deployed network (net.deploy(): eval mode, random flips off); got "
                f"training={net.training}, rand_flip={net.rand_flip}"
            )
        self.net = net
        self.train(False)  # the wrapper itself: exporters warn about a module left in training mode

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, 3, H, W) float32 in [0, 1] → seg (B, 1, R, C) logits, center (B, 1, R, C), offset (B, 2, R, C)."""
        out = self.net(image)
        return out["seg"], out["center"], out["offset"]


# ---------------------------------------------------------------------------------------------- exporters
def _example(image_size: Sequence[int], batch: int = EXAMPLE_BATCH) -> Tensor:
    h, w = int(image_size[0]), int(image_size[1])
    return torch.rand(batch, 3, h, w, generator=torch.Generator().manual_seed(0))


def _dynamic_shapes() -> dict[str, dict[int, Any]]:
    return {INPUT_NAME: {0: torch.export.Dim(BATCH_DIM, min=1)}}


def _cpu_graph(net: BEVNet) -> EvalGraph:
    """An EvalGraph over a float32 CPU copy of ``net`` when it lives elsewhere (the exporters trace on CPU)."""
    params = [*net.parameters(), *net.buffers()]
    on_cpu = all(
        p.device.type == "cpu" and (not p.is_floating_point() or p.dtype == torch.float32) for p in params
    )
    return EvalGraph(net if on_cpu else copy.deepcopy(net).float().cpu())


def export_program(net: BEVNet, image_size: Sequence[int]) -> torch.export.ExportedProgram:
    """``torch.export.export`` of the evaluation graph of ``net`` with a dynamic batch dimension."""
    graph = _cpu_graph(net)
    with torch.no_grad():
        return torch.export.export(graph, (_example(image_size),), dynamic_shapes=_dynamic_shapes())


def save_program(net: BEVNet, image_size: Sequence[int], path: str | Path) -> Path:
    """Export ``net`` (``export_program``) and write the program to ``path`` (``torch.export.save``, a .pt2)."""
    path = Path(path)
    torch.export.save(export_program(net, image_size), str(path))
    return path


def save_onnx(net: BEVNet, image_size: Sequence[int], path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """``torch.onnx.export`` of the evaluation graph of ``net`` to ``path``: named input/outputs, dynamic batch."""
    _check_opset(opset)
    path = Path(path)
    graph = _cpu_graph(net)
    with torch.no_grad(), _quiet_stdout():
        torch.onnx.export(
            graph,
            (_example(image_size),),
            str(path),
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            dynamic_shapes=_dynamic_shapes(),
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    _check_onnx_batch(path)
    return path


def _check_opset(opset: Any) -> None:
    if not isinstance(opset, int) or isinstance(opset, bool) or opset < MIN_OPSET:
        raise ExportError(
            f"export.opset={opset!r}: 4-D GridSample needs an ONNX opset ≥ {MIN_OPSET} (e.g. 18)"
        )


def _check_onnx_batch(path: Path) -> None:
    """Refuse an ONNX file whose input batch dimension came out fixed (the exporter falls back to the example's
    size when tracing specialised it); the file is removed."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    inputs = {i.name: i for i in model.graph.input}
    dims = inputs[INPUT_NAME].type.tensor_type.shape.dim if INPUT_NAME in inputs else []
    if not dims or not dims[0].dim_param:
        fixed = dims[0].dim_value if dims else "?"
        path.unlink(missing_ok=True)
        raise ExportError(
            f"the ONNX export fixed the batch dimension of `{INPUT_NAME}` to {fixed}: some op of the network "
            "specialises the batch size while tracing, so the file would only run at that batch; run "
            "format=torch_export to see the op (torch.export names it)"
        )


#: Loggers of the ONNX exporter's graph passes, which log every pass at INFO.
_ONNX_LOGGERS = ("onnx_ir", "onnxscript", "torch.onnx")


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """The ONNX exporter prints its progress steps and logs each graph pass at INFO; keep both out of the
    command's own summary (its warnings and errors still show)."""
    loggers = [logging.getLogger(name) for name in _ONNX_LOGGERS]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(max(lg.getEffectiveLevel(), logging.WARNING))
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def onnx_runner(path: str | Path, threads: int | None = None) -> Runner:
    """Run the ONNX file ``path`` in onnxruntime on the CPU (``CPUExecutionProvider``)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = int(threads)
    session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])

    def run(image: Tensor) -> Sequence[np.ndarray]:
        feed = {INPUT_NAME: image.detach().cpu().float().numpy()}
        return session.run(list(OUTPUT_NAMES), feed)

    return run


def program_runner(path: str | Path) -> Runner:
    """Load the ``.pt2`` program ``path`` with ``torch.export.load`` and run it."""
    module = torch.export.load(str(path)).module()

    def run(image: Tensor) -> Sequence[np.ndarray]:
        with torch.no_grad():
            out = module(image.cpu().float())
        return [t.numpy() for t in out]

    return run


def pretrained_runner(path: str | Path) -> Runner:
    """Load the pretrained folder ``path`` with ``BEVNet.from_pretrained`` and run its network."""
    net = BEVNet.from_pretrained(path)

    def run(image: Tensor) -> Sequence[np.ndarray]:
        return [t.numpy() for t in reference_outputs(net, image)]

    return run


# ---------------------------------------------------------------------------------------------- parity
def reference_outputs(net: BEVNet, image: Tensor) -> tuple[Tensor, ...]:
    """The PyTorch fp32 outputs the export is compared with, in ``OUTPUT_NAMES`` order (CPU tensors)."""
    graph = _cpu_graph(net)
    with torch.no_grad():
        return tuple(t.float().cpu() for t in graph(image.cpu().float()))


def check_parity(
    net: BEVNet,
    runner: Runner,
    frames: Tensor,
    tolerance: float = DEFAULT_TOLERANCE,
    batches: Sequence[int] = PARITY_BATCHES,
    fmt: str = "exported",
) -> dict[str, dict[str, float]]:
    """Max |Δ| per output between ``runner`` and ``net`` on the first ``b`` frames, for each batch size ``b``.

    Returns ``{"<b>": {"seg": Δ, "center": Δ, "offset": Δ}}``. Raises :class:`ParityError` (naming the output,
    batch, Δ and tolerance) when any Δ exceeds ``tolerance`` or is not finite, and :class:`ExportError` when the
    exported model returns outputs of other shapes than PyTorch's (a batch dimension that did not stay dynamic).
    """
    if frames.shape[0] < max(batches):
        raise ExportError(f"the parity check needs {max(batches)} frames, got {frames.shape[0]}")
    result: dict[str, dict[str, float]] = {}
    for b in batches:
        image = frames[:b]
        expected = reference_outputs(net, image)
        got = runner(image)
        deltas: dict[str, float] = {}
        for name, ref, out in zip(OUTPUT_NAMES, expected, got, strict=True):
            out = np.asarray(out)
            if out.shape != tuple(ref.shape):
                raise ExportError(
                    f"{fmt} model returned `{name}` of shape {out.shape} for a batch of {b}, PyTorch "
                    f"{tuple(ref.shape)}: the exported batch dimension is not dynamic"
                )
            deltas[name] = float(np.abs(out.astype(np.float64) - ref.numpy().astype(np.float64)).max())
        result[str(b)] = deltas
        for name, delta in deltas.items():
            if not delta <= tolerance:  # NaN fails too
                raise ParityError(fmt, name, b, delta, tolerance)
    return result


def parity_frames(
    loaded: LoadedModel, frames_dir: str | Path | None = None, count: int = max(PARITY_BATCHES)
) -> tuple[Tensor, str]:
    """``count`` network inputs (count, 3, H, W) float32 at the model's ``image_size`` and where they came from.

    The checkpoint's own data root when its stored config names one that exists (first frames, loaded as
    ``Dur360BEVDataset`` loads them); else the images of ``frames_dir`` (raw dual-fisheye frames, as
    ``bev360.predict`` takes them); else frames ray-cast by the synthetic renderer.
    """
    from bev360.data.frames import to_network_input

    size = (int(loaded.image_size[0]), int(loaded.image_size[1]))
    data = (loaded.run_config or {}).get("data") or {}
    root = data.get("root")
    if root and Path(str(root)).is_dir():
        from bev360.data import layout

        tree = layout.Layout(Path(str(root)))
        stems = tree.list_stems(str(data.get("version") or "initial"))[:count]
        if len(stems) < count:
            raise ExportError(
                f"the checkpoint's data root {root} holds {len(stems)} frame(s); the parity check needs {count}: "
                "pass export.frames=DIR with more"
            )
        images = [
            to_network_input(layout.read_image(tree.image_path(s)), "dual_fisheye", size, name=s)
            for s in stems
        ]
        return torch.stack(images), f"{count} frames of the checkpoint's data root {root}"
    if frames_dir is not None:
        from bev360.data.frames import PredictFrames, open_source

        source = open_source(frames_dir)
        if source.is_video or len(source.files) < count:
            raise ExportError(
                f"export.frames={frames_dir}: the parity check needs a folder of at least {count} images (raw "
                f"dual-fisheye frames); it holds {len(source.files)}"
            )
        dataset = PredictFrames(source.files[:count], "dual_fisheye", size, display=False)
        items = [dataset[i] for i in range(count)]
        for item in items:
            if "error" in item:
                raise ExportError(f"export.frames={frames_dir}: {item['source']}: {item['error']}")
        return torch.stack([item["image"] for item in items]), f"{count} images of {frames_dir}"
    return synthetic_frames(size, count), f"{count} frames of the synthetic renderer"


def synthetic_frames(image_size: tuple[int, int], count: int = max(PARITY_BATCHES), seed: int = 0) -> Tensor:
    """``count`` upright frames ray-cast by the synthetic renderer, (count, 3, H, W) float32 in [0, 1]."""
    import cv2

    from bev360.data.synthetic import frame_scene, render_frame

    h, w = image_size
    render_h = h + (h % 2)  # the renderer draws (H, 2H) frames, H even; resized as the dataset resizes
    images = []
    for i in range(count):
        rgb, _ = render_frame(frame_scene(seed, i), None, (render_h, 2 * render_h))
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        images.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0))
    return torch.stack(images)


# ---------------------------------------------------------------------------------------------- the command
@dataclass
class ExportOptions:
    """The ``export.*`` and ``hub.*`` options of ``conf/export.yaml``."""

    tolerance: float = DEFAULT_TOLERANCE
    frames: str | None = None
    opset: int = DEFAULT_OPSET
    repo_id: str | None = None
    private: bool | None = None


def export_model(
    loaded: LoadedModel, fmt: str, out: str | Path, options: ExportOptions | None = None
) -> dict[str, Any]:
    """Export ``loaded`` as ``fmt`` to ``out``, check parity on the reloaded export, write the record.

    Returns the record (also written to ``<out>.export.json`` beside ``out``). The export is written under a
    temporary name beside ``out`` and renamed into place after the parity check passed; on any failure it is
    removed and nothing is written.
    """
    opts = options or ExportOptions()
    if fmt not in FORMATS:
        raise ExportError(f"format={fmt!r}: expected one of {', '.join(FORMATS)}")
    if not (isinstance(opts.tolerance, int | float) and opts.tolerance > 0):
        raise ExportError(f"export.tolerance={opts.tolerance!r}: must be a positive number (default 1e-3)")
    if fmt == "onnx":
        _check_opset(opts.opset)
    out = Path(out).expanduser()
    if fmt == "hf":
        if out.exists() and not out.is_dir():
            raise ExportError(
                f"out={out} is a file; format=hf writes a folder (model.safetensors, config.json, ...)"
            )
    elif out.is_dir():
        raise ExportError(f"out={out} is a folder; format={fmt} writes one file (e.g. out=model.onnx)")
    _check_writable(out)
    token = _hub_token() if opts.repo_id else None  # before anything is written
    frames, frames_from = parity_frames(loaded, opts.frames)

    new_dirs = [d for d in (out.parent, *out.parent.parents) if not d.exists()]  # removed again on failure
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial{out.suffix}")
    start = time.perf_counter()
    try:
        runner: Runner
        if fmt == "onnx":
            save_onnx(loaded.net, loaded.image_size, tmp, opts.opset)
            export_s = time.perf_counter() - start
            runner = onnx_runner(tmp)
        elif fmt == "torch_export":
            save_program(loaded.net, loaded.image_size, tmp)
            export_s = time.perf_counter() - start
            runner = program_runner(tmp)
        else:
            loaded.net.save_pretrained(tmp, card=loaded.card_info())
            export_s = time.perf_counter() - start
            runner = pretrained_runner(tmp)
        check_start = time.perf_counter()
        deltas = check_parity(loaded.net, runner, frames, opts.tolerance, fmt=fmt)
        check_s = time.perf_counter() - check_start
        del runner
        _move_into_place(tmp, out)
    except BaseException:
        _remove(tmp)
        for folder in new_dirs:  # deepest first; only folders this call created, and only when empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    if fmt == "hf" and opts.repo_id:
        loaded.net.save_pretrained(
            out,
            card=loaded.card_info(),
            push_to_hub=True,
            repo_id=opts.repo_id,
            token=token,
            private=opts.private,
        )
    size = _size(out)
    record: dict[str, Any] = {
        "format": fmt,
        "file": str(out),
        "size_bytes": size,
        "source": loaded.source,
        "image_size": [int(v) for v in loaded.image_size],
        "grid": [loaded.grid.rows, loaded.grid.cols],
        "input": INPUT_NAME,
        "outputs": list(OUTPUT_NAMES),
        "dynamic_batch": None if fmt == "hf" else True,
        "opset": opts.opset if fmt == "onnx" else None,
        "parity": {
            "frames": frames_from,
            "tolerance": opts.tolerance,
            "max_abs_diff": deltas,
            "passed": True,
        },
        "hub_repo_id": opts.repo_id if fmt == "hf" else None,
        "export_s": round(export_s, 3),
        "check_s": round(check_s, 3),
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime") if fmt == "onnx" else None,
    }
    record_path = out.with_name(out.name + RECORD_SUFFIX)
    tmp_record = record_path.with_name(f".{record_path.name}.{os.getpid()}.partial")
    tmp_record.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp_record, record_path)
    record["record"] = str(record_path)
    return record


def _hub_token() -> str:
    from huggingface_hub import get_token

    token = get_token()  # HF_TOKEN in the environment, else the login `hf auth login` stored
    if not token:
        raise ExportError(
            "hub.repo_id is set but no Hugging Face token was found: export HF_TOKEN=... (a write token) or run "
            "`hf auth login`; a token is never taken from the command line or the config"
        )
    return token


def _move_into_place(tmp: Path, out: Path) -> None:
    if tmp.is_dir():
        if out.is_dir():
            for child in tmp.iterdir():  # the folder's own files; others already in `out` stay
                os.replace(child, out / child.name)
            tmp.rmdir()
        else:
            os.replace(tmp, out)
    else:
        os.replace(tmp, out)


def _check_writable(out: Path) -> None:
    """Refuse an ``out`` whose folder (or, an existing hf folder, itself) cannot take new files, naming ``out``:
    the write would otherwise fail late, on a hidden temporary name. Probed with a real file, as permissions
    alone do not tell (a read-only mount, an immutable folder, root)."""
    # Where the first new folder or file goes.
    parent = next((p for p in out.parents if p.exists()), Path("."))
    if not parent.is_dir():
        raise ExportError(
            f"out={out}: {parent} is a file, so nothing can be written under it; pass another out"
        )
    for folder in (parent, out) if out.is_dir() else (parent,):
        try:
            fd, probe = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".probe", dir=folder)
        except OSError as err:
            raise ExportError(
                f"out={out}: cannot write into {folder} ({err.strerror or err}); pass an out in a folder you can "
                "write to"
            ) from None
        os.close(fd)
        os.unlink(probe)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _version(module: str) -> str | None:
    import importlib.metadata

    try:
        return importlib.metadata.version(module)
    except importlib.metadata.PackageNotFoundError:
        return None


def format_summary(record: dict[str, Any]) -> str:
    """The lines the command prints: format, file, size, the parity Δ per batch, the times."""
    parity = record["parity"]
    deltas = "; ".join(
        f"batch {b}: " + ", ".join(f"{k} {v:.2e}" for k, v in d.items())
        for b, d in parity["max_abs_diff"].items()
    )
    opset = f", opset {record['opset']}" if record.get("opset") else ""
    lines = [
        f"exported {record['source']} as {record['format']}{opset} → {record['file']} "
        f"({record['size_bytes'] / 2**20:.1f} MiB)",
        f"parity vs PyTorch fp32 on {parity['frames']}: max |Δ| {deltas} (tolerance {parity['tolerance']:g})",
        f"time: export {record['export_s']:.1f} s, check {record['check_s']:.1f} s",
    ]
    if record.get("hub_repo_id"):
        lines.append(f"pushed to https://huggingface.co/{record['hub_repo_id']}")
    if record.get("record"):
        lines.append(f"wrote {record['record']}")
    return "\n".join(lines)


def export(cfg: DictConfig) -> dict[str, Any]:
    """Run ``conf/export.yaml``: load ``ckpt_path`` as data, export it as ``format`` to ``out``, print the summary."""
    for key in ("ckpt_path", "format", "out"):
        if OmegaConf.is_missing(cfg, key) or cfg.get(key) in (None, ""):
            raise ExportError(
                f"export needs {key}=...: python -m bev360.export ckpt_path=PATH format=onnx out=PATH"
            )
    fmt = str(cfg.format)
    if fmt not in FORMATS:
        raise ExportError(f"format={fmt!r}: expected one of {', '.join(FORMATS)}")
    opts_cfg = cfg.get("export") or {}
    hub_cfg = cfg.get("hub") or {}
    options = ExportOptions(
        tolerance=float(opts_cfg.get("tolerance", DEFAULT_TOLERANCE)),
        frames=None if opts_cfg.get("frames") is None else str(opts_cfg.get("frames")),
        opset=int(opts_cfg.get("opset", DEFAULT_OPSET)),
        repo_id=None if hub_cfg.get("repo_id") is None else str(hub_cfg.get("repo_id")),
        private=hub_cfg.get("private"),
    )
    if options.repo_id is not None and fmt != "hf":
        raise ExportError(f"hub.repo_id pushes a pretrained folder: use it with format=hf, not format={fmt}")
    # Refuses a crafted checkpoint before anything is built or written.
    loaded = load_model(str(cfg.ckpt_path))
    record = export_model(loaded, fmt, str(cfg.out), options)
    print(format_summary(record))
    return record


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="export")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: ``python -m bev360.export ckpt_path=PATH format=onnx|torch_export|hf out=PATH``."""
    with user_errors((ExportError,)):  # bad input or a failed parity check: one line, exit status 2
        export(cfg)


if __name__ == "__main__":
    hydra_command(main, "export", extra_errors=(ExportError,))
