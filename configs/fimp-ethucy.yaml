# ETH/UCY pedestrians (fimp data prepare --dataset ethucy): 8 observed + 12 future steps at 0.4 s,
# best-of-20 protocol, no map. Used by benchmarks/ethucy.py (which sets data.* per fold, the seed,
# trainer.max_steps and a wall-clock cap) and by the shipped ethucy-<fold> models.
# - M = 20 modes (the benchmark scores the best of 20), Z = 3 zones of 4 steps (1.6 s) each.
# - No lanes: both agent-lane modules are switched off (history_agent_lane / future_agent_lane),
#   so no parameters are created for them.
# - Small and shallow (C = 32, 2 encoder layers, 1 layer per interaction module): a 2-core CPU
#   shared by several jobs affords a few hundred steps per fold, and per-step displacement outputs
#   (loc_parametrization: delta) learn far faster than absolute positions at that budget.
# - Checkpoint selection on the fold's val/ split (all scored pedestrians' best-of-20 FDE);
#   hyperparameters were chosen on the zara1 fold's val/ split only (docs/results-ethucy.md).
seed: 0
out: outputs/ethucy/run
model:
  preset: small
  hidden: 32
  heads: 4
  dropout: 0.0
  num_modes: 20
  num_zones: 3
  top_k: 10
  encoder_layers: 2
  history_agent_layers: 1
  future_agent_layers: 1
  temporal_layers: 1
  loc_parametrization: delta
  history_agent_lane: false
  future_agent_lane: false
data:
  train: data/ethucy/eth/train
  val: data/ethucy/eth/val
  test: data/ethucy/eth/test
  batch_size: 8
  limit_val_scenes: 200
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 20
  grad_clip: 5.0
trainer:
  max_epochs: 3
  accelerator: cpu
  threads: 1
  val_check_interval: 100
  checkpoint_every_n_steps: 50
  monitor: val/all_minFDE_20
  log_every_n_steps: 10
  progress_bar: false
