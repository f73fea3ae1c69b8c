# Candidate recipe for `sim-av1` (round 2, issue 10; NOT shipped: it overfits after ~1 000 steps, see
# docs/training.md "C = 64 from scratch"): C = 64 with the smaller lane
# regions that docs/training.md "Why the map is used weakly" found sufficient (lanes beyond 20 m contributed
# nothing; 3x fewer keys), the confidence weight back at 1, a cosine schedule annealed over a fixed step
# budget, and EMA weights kept beside the raw ones (the better of the two on 1 000 val scenes is shipped).
#
#   fimp data sim --out data/sim-bench --preset bench
#   fimp train --config configs/fimp-sim-av1-c64.yaml
seed: 0
out: outputs/sim-av1-c64
model:
  preset: small
  hidden: 64
  heads: 4
  dropout: 0.0
  cls_weight: 1.0
  num_zones: 5
  top_k: 10
  loc_parametrization: delta
  lane_radius: 20.0
  future_lane_radius: 30.0
  future_lane_shift: 20.0
data:
  train: data/sim-bench/train
  val: data/sim-bench/val
  test: data/sim-bench/test
  batch_size: 16
  num_workers: 0
  limit_val_scenes: 400
optim:
  lr: 2.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 200
  grad_clip: 5.0
trainer:
  max_epochs: 100
  max_steps: 4200
  accelerator: cpu
  threads: 1
  val_check_interval: 500
  checkpoint_every_n_steps: 100
  log_every_n_steps: 50
  ema_decay: 0.999
