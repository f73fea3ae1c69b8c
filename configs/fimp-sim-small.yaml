# Small CPU config for the embedded SUMO dataset (`fimp data sim --preset demo`), used by `make demo`.
# Sized for a 2-core CPU and a fixed time budget (trainer.max_time minutes): C = 32 instead of the
# small preset's 64 (about 2.5x faster per step here, which matters more than width in 6 minutes),
# and per-step displacement outputs (model.loc_parametrization: delta), which reach useful
# trajectories within a few hundred steps where absolute positions need thousands. No dropout
# and a doubled confidence-loss weight: a few hundred steps neither overfit nor learn the mode
# probabilities otherwise (test minFDE_1 7.7 m instead of 13 m, minFDE_6 4.2 instead of 4.3).
# Measured on the 2-core dev machine, one thread: 0.5 s per step on a Zen 3 (2026-12-25, main 878d5d0: the
# 450 steps in 232 s, test minFDE_6 3.73 m and minFDE_1 6.82 m vs 6.84 m for constant velocity; README);
# round 1 took 0.9-1.6 s per step beside other jobs (200-330 steps in 5.5-6 minutes).
seed: 2024
out: outputs/demo/run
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
  train: data/sim-demo/train
  val: data/sim-demo/val
  test: data/sim-demo/test
  batch_size: 16
  num_workers: 0
  limit_val_scenes: 96     # validation every 50 steps stays cheap
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 20
  grad_clip: 5.0
trainer:
  max_epochs: 3            # 450 steps; the cosine schedule spans them, max_time may stop earlier
  max_time: 6.0
  accelerator: cpu
  threads: null            # the demo uses the idle cores (fimp train: torch's default)
  val_check_interval: 50
  checkpoint_every_n_steps: 50
  log_every_n_steps: 10
