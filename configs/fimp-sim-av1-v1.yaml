# Recipe of the FIRST `sim-av1` checkpoint (shipped 2026-12-15, replaced 2026-12-22 by the model of
# configs/fimp-sim-av1.yaml; docs/training.md describes both): the demo / ablation recipe (C = 32, 4 heads, no dropout, cls weight 2, delta outputs, lr 3e-3) for 2 epochs of
# `fimp data sim --out data/sim-bench --preset bench` (generator version 3, after the scene-selection
# fix), with a longer warm-up and validation on 400 val scenes every 500 steps.
#
#   fimp data sim --out data/sim-bench --preset bench
#   fimp train --config configs/fimp-sim-av1-v1.yaml
#
# trainer.ema_decay 0.999 keeps an average beside the raw weights; on 1 000 val scenes the raw weights
# of the final step were better at this budget (minFDE_6 2.83 vs 3.06 m, minFDE_1 5.67 vs 6.40 m; the
# 0.999 average spans ~1 000 of the 2 000 steps) and are what was shipped (docs/pretrained.md).
# Measured on the 2-core development machine, 1 thread, shared with other jobs: 2 006 steps in 61 min.
seed: 0
out: outputs/sim-av1-v1
model:
  preset: small
  hidden: 32
  heads: 4
  dropout: 0.0
  cls_weight: 2.0
  num_zones: 5
  top_k: 10
  loc_parametrization: delta
data:
  train: data/sim-bench/train
  val: data/sim-bench/val
  test: data/sim-bench/test
  batch_size: 16
  num_workers: 0
  limit_val_scenes: 400
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  grad_clip: 5.0
trainer:
  max_epochs: 2
  max_time: 95.0
  accelerator: cpu
  threads: 1
  val_check_interval: 500
  checkpoint_every_n_steps: 100
  log_every_n_steps: 50
  ema_decay: 0.999
