# Training recipe of the ablation benchmark (benchmarks/ablations.py) on `fimp data sim --preset bench`.
# Every variant trains with exactly this recipe; benchmarks/ablations.py only changes the model switch of
# the variant, the seed, the data folders and the step budget (trainer.max_steps is set by --budget-steps,
# so the cosine schedule anneals over the same number of optimiser steps for every variant).
#
# Round 2 (2026-12-13): the recipe of `make demo` (configs/fimp-sim-small.yaml), which learns far more
# per CPU minute than round 1's (C = 64, dropout 0.1, lr 1e-3, cls weight 1): measured on the 2-core
# machine, 1 thread, full FIMP 0.84 s per step at C = 32 vs 1.92 s at C = 64, so the 15-minute budget
# per model buys 600 steps instead of 200; round 1 left every trained variant's most probable mode
# worse than constant velocity (minFDE_1 13 m vs 9.1 m). Round 1's results are kept in
# benchmarks/results/ablations-round1/.
seed: 0
out: outputs/ablations/run
model:
  preset: small          # paper depths (4 / 1 / 3 / 1 / 3 / 4 layers), Z = 5, affinity top-10 (the full FIMP)
  hidden: 32
  heads: 4
  dropout: 0.0           # a fraction of one epoch cannot overfit; dropout only slows learning here
  cls_weight: 2.0        # the mode probabilities learn within the budget (minFDE_1)
  # per-step displacements summed over the horizon: the same outputs and loss, but it learns the metre
  # scale of 3 s futures within a few hundred steps (with "position", the paper's default, every variant
  # was still worse than constant velocity after 200 steps here: minFDE 16.9 m vs 9.1 m)
  loc_parametrization: delta
data:
  train: data/sim-bench/train
  val: null              # no validation during the benchmark runs: the last checkpoint is evaluated on test
  test: data/sim-bench/test
  batch_size: 16
  num_workers: 0
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 20
  grad_clip: 5.0
trainer:
  accelerator: cpu
  threads: 1             # one thread per training process; --workers runs several processes side by side
  checkpoint_every_n_steps: 100
  log_every_n_steps: 25
