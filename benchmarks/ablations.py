"""Reproduce the paper's ablations (Tables I-III) on the embedded SUMO benchmark.

    python benchmarks/ablations.py --tables core --seeds 5            # ~90 min on 2 CPU cores (600 steps)
    python benchmarks/ablations.py --tables all --seeds 3 --workers 4 # every row of Tables I-III
    python benchmarks/ablations.py --tables all --seeds 5 --budget-steps 20000 --accelerator gpu --workers 4 --gpus 2
    python benchmarks/ablations.py --tables all --seeds 5 --only-report   # rebuild the JSON and docs/results.md
    python benchmarks/ablations.py --data data/sim-dense --set trainer.ema_decay=0.999 --budget-steps 3000  # val-selected weights

Every trained variant gets the same recipe (``configs/fimp-sim-bench.yaml``, plus ``--set key=value``
overrides), the same data (``--data``) and the same **number of optimiser steps** (``--budget-steps``;
the cosine schedule anneals over exactly these steps), so a slower variant is not starved of
updates. ``--budget-minutes M`` instead gives every variant M minutes: a 10-step probe measures its
step time and converts the minutes into its own step count (slower variants then get fewer steps;
the JSON records them).

Each (variant, seed) is one job in its own process (``--workers`` of them side by side, one torch
thread each): ``fimp.train.runner.fit`` (the code of ``fimp train``) with ``trainer.max_steps`` =
the budget, then :func:`fimp.evaluate.evaluate` of the final weights on the test split (networks
and seeds unseen in training), written to ``OUT/ablations/<variant>-s<seed>.json``. A job whose
result file exists is not run again; a killed job resumes from its ``last.ckpt``, one killed after
its training only evaluates (runs live under ``OUT/ablations/runs/``, ignored by git).

Which final weights (``--weights``, as ``fimp pretrained export --weights``): without
``trainer.ema_decay`` in the recipe the saved ones, the only ones there are. With it, ``select``
(the default) evaluates both the EMA average (``saved``) and the optimiser's own weights (``raw``)
on the first ``--select-scenes`` N (1000) scenes of the data's val split and evaluates only the one
with the lower focal brier-minFDE_6 on test; ``saved`` / ``raw`` take one of them without a
selection (``raw`` without an EMA is refused before any job starts). The result file records the
evaluated weights and both candidates' val metrics; the report states the weights of every row
(result files made before this are "saved weights (EMA if the recipe had it), no selection").

Then, in the main process: latency at batch 1 (one
thread), the top-k hit-rate and before/after analysis (:mod:`fimp.analysis`), the figures,
``OUT/ablations.json`` and ``docs/results.md`` (only the part between the GENERATED markers is
rewritten, so hand-written notes survive).

The code lives in the package ``benchmarks/ablation/`` (variants, jobs, evaluation, report, cli);
this file is its entry point. It imports nothing of fimp before the pinned copy of ``src/fimp``
is on ``sys.path`` (see ``ablation.jobs.pin_code``). The driver itself is not pinned: where the pinned
copy lacks a fimp name the driver imports (it predates it), the run stops at once and says which
commit's driver to run instead (``git worktree add DIR COMMIT``, then ``DIR/benchmarks/ablations.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ablation.cli import main  # noqa: E402 - after the path set-up above

if __name__ == "__main__":
    sys.exit(main())
