"""Shipped (pretrained) checkpoints, loadable by name wherever a checkpoint is accepted.

The checkpoints live in the package as data files, ``fimp/checkpoints/<name>.ckpt`` (each at
most :data:`MAX_CHECKPOINT_BYTES`), next to ``fimp/checkpoints/registry.json``, which holds one
entry per shipped model::

    {"format": "fimp-pretrained-registry", "format_version": 1,
     "models": {"ethucy-eth": {"file": "ethucy-eth.ckpt", "sha256": "...", "size_bytes": 123,
                               "description": "...", "data": {...}, "command": "...",
                               "steps": 1234, "cpu_hours": 0.2, "machine": "...",
                               "metrics": {...}}}}

Names (:data:`KNOWN_NAMES`): ``sim-av1``, ``sim-av2`` (SUMO data, Argoverse 1 / 2 horizons) and
``ethucy-<fold>`` for the five ETH/UCY leave-one-out folds. Only the ones whose file is present
are *available* (:func:`available`); the others are known names without shipped weights yet.

Everywhere a checkpoint is accepted (``fimp eval|predict|submit|viz --ckpt``,
:meth:`fimp.predict.Predictor.from_checkpoint`) a path to an existing file is used as before; an
argument that is not an existing file and looks like a name (no folder part, no ``.ckpt``
suffix) is looked up here (:func:`resolve`). :meth:`fimp.predict.Predictor.from_pretrained`
takes names only. Files are checked against the registry's sha256 before loading (a truncated
file or a Git LFS pointer fails with a message saying so) and are read with
``torch.load(weights_only=True)`` like any checkpoint.

``FIMP_PRETRAINED_DIR`` (environment) points the registry at another folder holding the same
layout (a private model zoo, or tests).

Shipped files hold only what inference needs (the ``fimp`` header and the model weights): the
optimizer state of a training checkpoint is dropped by :func:`export_checkpoint`, which is
also what ``fimp pretrained add`` uses to add or replace an entry.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

__all__ = [
    "KNOWN_NAMES",
    "MAX_CHECKPOINT_BYTES",
    "PretrainedError",
    "registry_dir",
    "load_registry",
    "available",
    "info",
    "path",
    "looks_like_name",
    "checkpoint_weights",
    "resolve",
    "export_checkpoint",
    "register",
]

#: every name a shipped model can have (the issue's naming); listed as available when shipped
KNOWN_NAMES: tuple[str, ...] = (
    "sim-av1",
    "sim-av2",
    "ethucy-eth",
    "ethucy-hotel",
    "ethucy-univ",
    "ethucy-zara1",
    "ethucy-zara2",
)
#: a shipped checkpoint must stay small enough to live in the git repository
MAX_CHECKPOINT_BYTES = 10 * 1024 * 1024
REGISTRY_FORMAT = "fimp-pretrained-registry"
REGISTRY_FORMAT_VERSION = 1
REGISTRY_FILE = "registry.json"


class PretrainedError(ValueError):
    """A pretrained name is unknown / not shipped, or its file is damaged; the message says which."""


def registry_dir() -> Path:
    """The folder holding ``registry.json`` and the ``.ckpt`` files (``FIMP_PRETRAINED_DIR`` or the package's)."""
    env = os.environ.get("FIMP_PRETRAINED_DIR")
    return Path(env) if env else Path(__file__).resolve().parent / "checkpoints"


def load_registry(root: str | Path | None = None) -> dict[str, Any]:
    """The parsed registry (``{"models": {}}`` when the folder has none)."""
    root = Path(root) if root is not None else registry_dir()
    f = root / REGISTRY_FILE
    if not f.is_file():
        return {"format": REGISTRY_FORMAT, "format_version": REGISTRY_FORMAT_VERSION, "models": {}}
    try:
        reg = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PretrainedError(f"pretrained registry {f} cannot be read: {e}") from None
    if not isinstance(reg, dict) or reg.get("format") != REGISTRY_FORMAT or not isinstance(reg.get("models"), dict):
        raise PretrainedError(f"{f} is not a fimp pretrained registry (format {REGISTRY_FORMAT!r} expected)")
    if reg.get("format_version") != REGISTRY_FORMAT_VERSION:
        raise PretrainedError(
            f"{f} has registry format version {reg.get('format_version')}, this fimp reads {REGISTRY_FORMAT_VERSION}"
        )
    return reg


def available(root: str | Path | None = None) -> list[str]:
    """Names whose checkpoint file is present, in :data:`KNOWN_NAMES` order (then any others, sorted)."""
    root = Path(root) if root is not None else registry_dir()
    models = load_registry(root)["models"]
    present = {n for n, e in models.items() if (root / str(e.get("file", f"{n}.ckpt"))).is_file()}
    return [n for n in KNOWN_NAMES if n in present] + sorted(present - set(KNOWN_NAMES))


def _unknown_message(name: str, root: Path) -> str:
    avail = available(root)
    shipped = ", ".join(avail) if avail else "none"
    if name in KNOWN_NAMES:
        return (f"pretrained model {name!r} is not shipped with this fimp (available: {shipped}); "
                "pass a checkpoint file instead")
    return (f"unknown pretrained model {name!r} (available: {shipped}; known names: {', '.join(KNOWN_NAMES)}); "
            "or pass the path of a checkpoint file")


def info(name: str, root: str | Path | None = None) -> dict[str, Any]:
    """The registry entry (metadata) of an available model."""
    root = Path(root) if root is not None else registry_dir()
    entry = load_registry(root)["models"].get(name)
    if entry is None or not (root / str(entry.get("file", f"{name}.ckpt"))).is_file():
        raise PretrainedError(_unknown_message(name, root))
    return dict(entry)


def _sha256(p: Path) -> str:
    h = hashlib.sha256()
    with p.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def path(name: str, root: str | Path | None = None, verify: bool = True) -> Path:
    """The checkpoint file of an available model, checked against the registry's sha256."""
    root = Path(root) if root is not None else registry_dir()
    entry = info(name, root)
    p = root / str(entry.get("file", f"{name}.ckpt"))
    if verify and entry.get("sha256"):
        digest = _sha256(p)
        if digest != entry["sha256"]:
            head = p.read_bytes()[:64]
            hint = (" (it is a Git LFS pointer: run `git lfs pull`)" if head.startswith(b"version https://git-lfs")
                    else " (damaged or replaced; reinstall fimp)")
            raise PretrainedError(f"pretrained model {name!r}: {p} does not match its registry checksum{hint}")
    return p


def looks_like_name(arg: str | Path) -> bool:
    """True for ``sim-av1``-like arguments: no folder part and no ``.ckpt`` / ``.pt`` suffix."""
    s = str(arg)
    return bool(s) and "/" not in s and os.sep not in s and not s.endswith((".ckpt", ".pt", ".pth"))


def resolve(arg: str | Path) -> Path:
    """A checkpoint argument -> file: an existing file as given, else a pretrained name.

    Raises:
        PretrainedError: ``arg`` is no existing file and looks like a name that is not available.
        FileNotFoundError: ``arg`` is a path (has a folder part or a checkpoint suffix) that does not exist.
    """
    p = Path(arg)
    if p.is_file():
        return p
    if looks_like_name(arg):
        return path(str(arg))
    raise FileNotFoundError(f"checkpoint {p} does not exist")


WEIGHT_CHOICES = ("saved", "raw")


def checkpoint_weights(ckpt: dict, weights: str, src: str | Path) -> tuple[dict, str]:
    """The state dict of ``weights`` ("saved" / "raw") in a loaded training checkpoint, and the label
    its header records ("saved" for a checkpoint without weight averaging).

    Raises:
        PretrainedError: ``weights="raw"`` on a checkpoint trained without weight averaging, or
            an unknown ``weights`` value.
    """
    if weights not in WEIGHT_CHOICES:
        raise PretrainedError(f"weights must be one of {', '.join(WEIGHT_CHOICES)}, got {weights!r}")
    state = ckpt["state_dict"]
    if weights == "raw":
        state = ckpt.get("current_model_state")
        if not isinstance(state, dict):
            raise PretrainedError(
                f"{src} has no raw weights beside its saved ones (it was not trained with trainer.ema_decay); "
                "use weights='saved'")
    return state, weights if "current_model_state" in ckpt else "saved"


def export_checkpoint(src: str | Path, dst: str | Path, extra_meta: dict | None = None,
                      weights: str = "saved") -> Path:
    """Write the inference part of a training checkpoint (``fimp`` header + weights) to ``dst``.

    The Lightning optimizer / loop state is dropped (a shipped model is not resumed), which
    makes a checkpoint about a third of its training size. ``extra_meta`` is merged into the
    header under ``"pretrained"``.

    ``weights``: ``"saved"`` takes the checkpoint's ``state_dict`` (with ``trainer.ema_decay``
    that is the moving average); ``"raw"`` takes the optimiser's own weights of that step, which
    Lightning's weight averaging keeps under ``current_model_state`` (at short budgets the raw
    weights can be the better model, so both must be exportable and comparable).

    Raises:
        PretrainedError: ``weights="raw"`` on a checkpoint trained without weight averaging, or
            an unknown ``weights`` value.
    """
    import torch

    from fimp.checkpoint import read_checkpoint

    if weights not in WEIGHT_CHOICES:
        raise PretrainedError(f"weights must be one of {', '.join(WEIGHT_CHOICES)}, got {weights!r}")
    ckpt = read_checkpoint(src)
    meta = dict(ckpt["fimp"])
    if extra_meta:
        meta["pretrained"] = dict(extra_meta)
    state, meta["weights"] = checkpoint_weights(ckpt, weights, src)
    weights_ = {k: v for k, v in state.items() if k.startswith("model.")}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    torch.save({"fimp": meta, "state_dict": weights_}, tmp)
    tmp.replace(dst)
    return dst


def register(name: str, src: str | Path, metadata: dict[str, Any] | None = None,
             root: str | Path | None = None, weights: str = "saved") -> dict[str, Any]:
    """Add (or replace) ``name`` in the registry of ``root``: export ``src`` and record its metadata.

    ``metadata`` should say what a model card says: ``data``, ``command``, ``steps``,
    ``cpu_hours``, ``machine``, ``metrics``. ``weights`` as in :func:`export_checkpoint`.
    Returns the new registry entry.

    Raises:
        PretrainedError: a bad name, or the exported file exceeds :data:`MAX_CHECKPOINT_BYTES`.
    """
    root = Path(root) if root is not None else registry_dir()
    if not looks_like_name(name) or not name.replace("-", "").replace("_", "").isalnum():
        raise PretrainedError(f"{name!r} is not a valid model name (letters, digits, '-', '_')")
    reg = load_registry(root)
    dst = root / f"{name}.ckpt"
    export_checkpoint(src, dst, {"name": name}, weights=weights)
    size = dst.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        dst.unlink()
        raise PretrainedError(f"{name}: the exported checkpoint has {size} bytes, more than the {MAX_CHECKPOINT_BYTES} allowed")
    entry = {**(metadata or {}), "file": dst.name, "sha256": _sha256(dst), "size_bytes": size}
    reg["models"][name] = entry
    reg["models"] = dict(sorted(reg["models"].items(), key=lambda kv: (
        KNOWN_NAMES.index(kv[0]) if kv[0] in KNOWN_NAMES else len(KNOWN_NAMES), kv[0])))
    f = root / REGISTRY_FILE
    tmp = f.with_name(f".{f.name}.tmp")
    tmp.write_text(json.dumps(reg, indent=2) + "\n")
    tmp.replace(f)
    return entry
