# Small CPU config for the embedded SUMO dataset (`fimp data sim --preset demo`), used by `make demo`.
# Bounded by time: trainer.max_time minutes on 2 CPU cores.
seed: 2024
out: outputs/demo/run
model:
  preset: small          # C = 64
  dropout: 0.1
  num_zones: 5
  top_k: 10
data:
  train: data/sim-demo/train
  val: data/sim-demo/val
  test: data/sim-demo/test
  batch_size: 16
  num_workers: 0
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  grad_clip: 5.0
trainer:
  max_epochs: 30
  max_time: 6.0
  accelerator: cpu
  threads: 2
  checkpoint_every_n_steps: 100
  log_every_n_steps: 10
