"""The fimp checkpoint format and the network builder, without Lightning.

``fimp train`` writes Lightning checkpoints that carry a plain-dict ``fimp`` header
(``format``, ``format_version``, ``fimp_version``, ``model_config``, ``data``, ``run_config``);
:mod:`fimp.predict` reads them with ``torch.load(weights_only=True)``. Both sides take the
constants from here, so prediction and evaluation never import the training stack.
"""

from __future__ import annotations

from torch import nn

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "build_model"]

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
