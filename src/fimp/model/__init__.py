"""The FIMP model: configuration, network, outputs and loss.

>>> from fimp.model import FIMP, FIMPConfig
>>> model = FIMP(FIMPConfig.preset("small"))
"""

from fimp.model.config import MATCHING_STRATEGIES, PRESETS, FIMPConfig
from fimp.model.fimp import FIMP, FIMPOutput
from fimp.model.loss import endpoint_error, fimp_loss, laplace_nll, wta_best_mode

__all__ = [
    "FIMP",
    "FIMPConfig",
    "FIMPOutput",
    "MATCHING_STRATEGIES",
    "PRESETS",
    "fimp_loss",
    "laplace_nll",
    "wta_best_mode",
    "endpoint_error",
]
