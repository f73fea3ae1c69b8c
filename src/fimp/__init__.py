"""fimp: Future Interaction Modeling for multi-agent motion Prediction.

Package map:

* :mod:`fimp.data` — the common scene representation, the on-disk cache, model inputs and
  one adapter module per source (Argoverse 1, Argoverse 2, the SUMO simulator).
* :mod:`fimp.model` — the FIMP network, its configuration and loss.
* :mod:`fimp.metrics` — minADE / minFDE / MR / brier, multi-agent world metrics, overlap rate.
* :mod:`fimp.train`, :mod:`fimp.predict` — Lightning training and the inference API.
* :mod:`fimp.export`, :mod:`fimp.streaming` — ONNX / TorchScript export, inference backends and
  the streaming predictor (``fimp.StreamingPredictor``).
* :mod:`fimp.cli` — the ``fimp`` command line.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # lazy so `import fimp` (and `fimp --help`) does not import torch
    if name in ("Predictor", "Prediction"):
        from fimp import predict

        return getattr(predict, name)
    if name in ("StreamingPredictor", "Observation"):
        from fimp import streaming

        return getattr(streaming, name)
    raise AttributeError(f"module 'fimp' has no attribute {name!r}")
