# Recipe of the shipped `sim-av1` checkpoint (fimp.pretrained, docs/pretrained.md; since 2026-12-22):
# FIMP C = 32, 4 heads, delta outputs, no dropout, cls weight 1, the smaller lane regions of
# docs/training.md (history lanes within 20 m; future lanes within 30 m of the point 20 m ahead: 3x
# fewer lane keys than the 50 / 100 m defaults), EMA 0.999, one 5 000-step cosine, trained on the wider
# network set of `--preset bench-wide --scenes 24000 --seed 7` (19 224 training scenes from ~180
# networks) and validated during training on its own val split; the shipped weights were chosen on the
# bench val split and scored on the bench test split (networks of both unseen in training).
#
#   fimp data sim --out data/sim-wide24k --preset bench-wide --scenes 24000 --seed 7
#   fimp data sim --out data/sim-bench --preset bench       # val / test of the model card
#   fimp train --config configs/fimp-sim-av1.yaml
#
# Measured on the 2-core development machine (AMD EPYC), 1 thread, beside a second run of the same
# size: 5 000 steps in 91 minutes, 1.39 CPU-hours.
# The shipped weights come from further stages on top of this one (first a warm restart, 7 500 more steps,
# 1.66 CPU-hours, docs/training.md):
#
#   fimp pretrained export --ckpt outputs/sim-av1/checkpoints/last.ckpt --out stage1-raw.ckpt --weights raw
#   fimp train --config configs/fimp-sim-av1.yaml --init stage1-raw.ckpt --seed 1 out=outputs/sim-av1-s2 \
#       optim.lr=1.0e-3 optim.warmup_steps=100 trainer.max_steps=7500
#
# and a third stage on top of the second (another warm restart from stage 2's EMA weights, the sim-av1
# shipped before; 5 000 steps, 1.12 CPU-hours, 4.17 CPU-hours in all):
#
#   fimp train --config configs/fimp-sim-av1.yaml --init stage2-ema.ckpt --seed 2 out=outputs/sim-av1-s3 \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=5000
#
# The same recipe with the three lane options on (model.lane_features=scaled model.lane_distance_bias=true model.lane_context=true) was worse on val
# (docs/training.md, "Wide data, 5 000 steps").
seed: 0
out: outputs/sim-av1
model:
  preset: small
  hidden: 32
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
  train: data/sim-wide24k/train
  val: data/sim-wide24k/val
  test: data/sim-bench/test
  batch_size: 16
  num_workers: 0
  limit_val_scenes: 400
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 200
  grad_clip: 5.0
trainer:
  max_epochs: -1
  max_steps: 5000
  max_time: 170.0
  accelerator: cpu
  threads: 1
  val_check_interval: 1000
  checkpoint_every_n_steps: 100
  log_every_n_steps: 50
  ema_decay: 0.999
