"""The FIMP model: configuration, network and outputs (the loss is in :mod:`fimp.train.loss`).

>>> from fimp.model import FIMP, FIMPConfig
>>> model = FIMP(FIMPConfig.preset("small"))
"""

from fimp.model.checkpoint import upgrade_state_dict
from fimp.model.config import MATCHING_STRATEGIES, PRESETS, FIMPConfig
from fimp.model.fimp import FIMP, FIMPOutput

__all__ = ["FIMP", "FIMPConfig", "FIMPOutput", "MATCHING_STRATEGIES", "PRESETS", "upgrade_state_dict"]
