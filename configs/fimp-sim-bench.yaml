# Training recipe of the ablation benchmark (benchmarks/ablations.py) on `fimp data sim --preset bench`.
# Every variant trains with exactly this recipe; benchmarks/ablations.py only changes the model switch of
# the variant, the seed, the data folders and the step budget (trainer.max_steps is set by --budget-steps,
# so the cosine schedule anneals over the same number of optimiser steps for every variant).
seed: 0
out: outputs/ablations/run
model:
  preset: small          # C = 64, 8 heads, paper depths; Z = 5, affinity top-10 (the full FIMP)
  dropout: 0.1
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
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 20
  grad_clip: 5.0
trainer:
  accelerator: cpu
  threads: 1             # one thread per training process; --workers runs several processes side by side
  checkpoint_every_n_steps: 100
  log_every_n_steps: 25
