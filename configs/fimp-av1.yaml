# FIMP on Argoverse 1, the paper's recipe (C = 128, batch 32, 64 epochs, AdamW lr 5e-4,
# wd 1e-4, dropout 0.1, top-k = 10, Z = 5 zones, cosine annealing).
# Prepare the caches first:  fimp data prepare --dataset av1 --root AV1_ROOT --split train --out data/av1/train  (and val, test)
# Train:  fimp train --config configs/fimp-av1.yaml --devices 4 --precision bf16-mixed
seed: 2024
out: outputs/fimp-av1
model:
  preset: paper          # C = 128, 8 heads, 1 A-L + 3 A-A history layers, radii 50/50/100 m
  hidden: 128
  dropout: 0.1
  num_zones: 5
  top_k: 10
  matching: affinity
data:
  train: data/av1/train
  val: data/av1/val
  test: data/av1/test
  batch_size: 32         # per device; the paper trains with 32 in total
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
