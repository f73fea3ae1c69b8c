"""The ablation benchmark behind ``benchmarks/ablations.py`` (paper Tables I-III on simulated traffic).

* :mod:`.common`: paths of the results, the one-line error type, JSON helpers.
* :mod:`.variants`: the one table of variants (model switch, row labels, the paper's numbers).
* :mod:`.jobs`: configs, budget, resume, one job (``fimp.train.runner.fit`` with a step budget,
  the choice of the final weights (``--weights``: saved / raw / selected on val), then
  ``fimp.evaluate``) and the pool of job processes; the code pin.
* :mod:`.evaluation`: constant velocity, latency, the top-k / comparison analysis
  (:mod:`fimp.analysis`) and the before/after figures of finished checkpoints.
* :mod:`.report`: ``ablations.json`` (mean and spread over seeds, headline) and ``docs/results.md``.
* :mod:`.cli`: the command line.

No module imports fimp at import time: the entry script must first put the pinned copy of
``src/fimp`` on ``sys.path`` (:func:`.jobs.pin_code`).
"""
