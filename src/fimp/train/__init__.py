"""Training: configs, the Lightning data module and module, and the ``fimp train`` runner.

* :mod:`fimp.train.config` — YAML configs with dotted overrides.
* :mod:`fimp.train.datamodule` — :class:`FimpDataModule` over prepared caches.
* :mod:`fimp.train.module` — :class:`FimpLightningModule` (AdamW, cosine, NaN guard, val metrics).
* :mod:`fimp.train.runner` — :func:`fit`, the body of ``fimp train``.
"""
