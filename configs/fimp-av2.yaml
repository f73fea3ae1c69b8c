# FIMP on Argoverse 2 (50 history / 60 future steps): the paper's recipe with AV2 horizons.
# 60 future steps with Z = 5 zones gives 12 steps per zone.
# Prepare:  fimp data prepare --dataset av2 --root AV2_ROOT --split train --out data/av2/train  (and val, test)
seed: 2024
out: outputs/fimp-av2
model:
  preset: paper-av2
  hidden: 128
  dropout: 0.1
  num_zones: 5
  top_k: 10
  matching: affinity
data:
  train: data/av2/train
  val: data/av2/val
  test: data/av2/test
  batch_size: 32
  num_workers: 8
optim:
  lr: 5.0e-4
  weight_decay: 1.0e-4
  grad_clip: 5.0
trainer:
  max_epochs: 64
  precision: "32"
  devices: 1
  checkpoint_every_n_steps: 1000
  log_every_n_steps: 50
