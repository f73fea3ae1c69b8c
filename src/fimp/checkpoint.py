"""The fimp checkpoint format and the network builder, without Lightning.

``fimp train`` writes Lightning checkpoints that carry a plain-dict ``fimp`` header
(``format``, ``format_version``, ``fimp_version``, ``model_config``, ``data``, ``run_config``);
:mod:`fimp.predict` reads them with ``torch.load(weights_only=True)``. Both sides take the
constants from here, so prediction and evaluation never import the training stack.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "CheckpointError", "build_model", "read_checkpoint"]

CHECKPOINT_FORMAT = "fimp-checkpoint"
#: bump when the checkpoint layout or the meaning of stored weights changes
#: (2: the network's modules grouped as the paper's figure; format 1 loads with renamed keys,
#: see fimp.model.checkpoint)
CHECKPOINT_FORMAT_VERSION = 2


def build_model(model_config: dict) -> nn.Module:
    """Build the FIMP network from a plain config dict (``FIMPConfig.to_dict()`` layout), with
    the fast path on (the same function as the plain paper maths, faster)."""
    from fimp.model import FIMP, FIMPConfig

    return FIMP(FIMPConfig.from_dict(model_config), fast_path=True)


class CheckpointError(ValueError):
    """A checkpoint cannot be used; the message names the file and the reason."""


def read_checkpoint(path: str | Path) -> dict:
    """``torch.load(weights_only=True)`` of a fimp checkpoint file, with checks and clear errors.

    A format-1 checkpoint is returned with its weights renamed to the current module layout.
    (:func:`fimp.predict.load_checkpoint` also accepts the names of shipped models.)
    """
    from fimp import __version__

    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder; give the checkpoint file "
                              f"(e.g. {path / 'checkpoints' / 'best.ckpt'})")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors, truncated files
        raise CheckpointError(f"checkpoint {path} {_load_failure(e)}") from None
    meta = ckpt.get("fimp") if isinstance(ckpt, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a fimp checkpoint (no 'fimp' header; was it written by `fimp train`?)")
    if meta.get("format_version") == 1 and isinstance(ckpt.get("state_dict"), dict):
        from fimp.model.checkpoint import upgrade_state_dict

        try:  # the same weights under the names of the old module layout
            ckpt["state_dict"] = upgrade_state_dict(ckpt["state_dict"], 1, prefix="model.")
        except ValueError as e:
            raise CheckpointError(f"{path}: {e}") from None
        meta["format_version"] = CHECKPOINT_FORMAT_VERSION
    if meta.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format {meta.get('format_version')} (written by fimp {meta.get('fimp_version')}); "
            f"this fimp {__version__} reads formats 1 and {CHECKPOINT_FORMAT_VERSION}: retrain or use the matching fimp version"
        )
    if "state_dict" not in ckpt:
        raise CheckpointError(f"{path} holds no weights (state_dict missing)")
    return ckpt


def _load_failure(e: BaseException) -> str:
    """Why ``torch.load(weights_only=True)`` failed, in fimp's words: torch's own message suggests
    loading with ``weights_only=False``, which would run the file's pickled code, so it is never shown."""
    text = str(e)
    if "Unsupported operand" in text or "invalid load key" in text:
        return "is not a torch checkpoint (neither a zip archive nor a pickle of weights)"
    if "Weights only load failed" in text or "Unsupported global" in text or type(e).__name__ == "UnpicklingError":
        return ("holds pickled Python objects besides tensors and plain values; fimp loads checkpoints without "
                "running code (weights_only) and refuses it. Use a checkpoint written by `fimp train`")
    if "zip archive" in text or "central directory" in text or isinstance(e, EOFError):
        return "is truncated or not a torch checkpoint (the file ends early or is not a zip archive); write it again"
    first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
    return f"cannot be loaded ({type(e).__name__}: {first[:200]})"
