# Recipe of the shipped `sim-av2` checkpoint (issue 10): the round-2 sim-av1 recipe (C = 64, cosine over a
# fixed step budget, EMA kept beside the raw weights) with Argoverse 2 horizons (50 history + 60 future
# steps at 10 Hz; Z = 5 zones of 12 steps) and lane regions grown with the 6 s horizon (history 25 m;
# future disc of 50 m shifted 40 m forward, reaching 90 m ahead). Radii not tuned (no CPU budget for it).
#
#   fimp data sim --out data/sim-bench-av2 --preset bench --horizon av2
#   fimp train --config configs/fimp-sim-av2.yaml
#
# The shipped weights come from six more stages on top of this one (docs/pretrained.md), warm restarts on
# wider data (209 networks instead of 83). Stage 2: 2 480 steps of a 2 600-step cosine (stopped by max_time
# at 0.5% of the peak learning rate), 1.53 CPU-hours. Stage 3, from stage 2's raw weights with a lower peak:
# 2 400 steps, 1.46 CPU-hours. Stage 4, the same from stage 3's raw weights (seed 3, max_time 110): 2 400
# steps, 1.48 CPU-hours. Stage 5, the same from stage 4's raw weights (seed 4, max_time 120; killed by the
# end of a session and resumed with --resume): 2 400 steps, 1.79 CPU-hours. Stage 6, from stage 5's raw weights
# on the same wide scenes from generator version 4 (the lanes within every agent's reach; seed 5): 2 000 steps,
# 1.41 CPU-hours. Stage 8 (stage 7 was tried and not shipped), from stage 6's raw weights with the
# probability-weighted off-road loss (seed 7): 2 000 steps, 1.32 CPU-hours. Stage 10 (stage 9 was tried and not
# shipped), a fine-tune from stage 8's raw weights whose off-road term moves only the mode probabilities (seed 11):
# 800 steps, 0.50 CPU-hours. Stages 11 to 13, three such fine-tunes (weights 20, 60, 60; seeds 13, 17, 19; 0.56 + 0.55
# + 0.54 CPU-hours) with model.confidence_lane_distance=true; 12.72 in all; the raw weights of stage 13's last step are
# shipped:
#
#   fimp data sim --out data/sim-wide-av2 --preset bench-wide --horizon av2 --scenes 12000 --seed 11
#   fimp train --config configs/fimp-sim-av2.yaml --init <stage 1 weights> --seed 1 out=outputs/sim-av2-s2 \
#       data.train=data/sim-wide-av2/train data.val=data/sim-wide-av2/val \
#       optim.lr=1.0e-3 optim.warmup_steps=100 trainer.max_steps=2600 trainer.max_time=95.0
#   fimp pretrained export --ckpt outputs/sim-av2-s2/checkpoints/last.ckpt --weights raw --out s2-raw.pt
#   fimp train --config configs/fimp-sim-av2.yaml --init s2-raw.pt --seed 2 out=outputs/sim-av2-s3 \
#       data.train=data/sim-wide-av2/train data.val=data/sim-wide-av2/val \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=2400 trainer.max_time=100.0
#   fimp pretrained export --ckpt outputs/sim-av2-s3/checkpoints/last.ckpt --weights raw --out s3-raw.pt
#   fimp train --config configs/fimp-sim-av2.yaml --init s3-raw.pt --seed 3 out=outputs/sim-av2-s4 \
#       data.train=data/sim-wide-av2/train data.val=data/sim-wide-av2/val \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=2400 trainer.max_time=110.0
#   fimp pretrained export --ckpt outputs/sim-av2-s4/checkpoints/last.ckpt --weights raw --out s4-raw.pt
#   fimp train --config configs/fimp-sim-av2.yaml --init s4-raw.pt --seed 4 out=outputs/sim-av2-s5 \
#       data.train=data/sim-wide-av2/train data.val=data/sim-wide-av2/val \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=2400 trainer.max_time=120.0
#   fimp pretrained export --ckpt outputs/sim-av2-s5/checkpoints/last.ckpt --weights raw --out s5-raw.pt
#   fimp data sim --out data/sim-wide-av2-v4 --preset bench-wide --horizon av2 --scenes 12000 --seed 11
#   fimp train --config configs/fimp-sim-av2.yaml --init s5-raw.pt --seed 5 out=outputs/sim-av2-s6 \
#       data.train=data/sim-wide-av2-v4/train data.val=data/sim-wide-av2-v4/val \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=2000 trainer.max_time=110.0
#   fimp pretrained export --ckpt outputs/sim-av2-s6/checkpoints/last.ckpt --weights raw --out s6-raw.pt
#   fimp train --config configs/fimp-sim-av2.yaml --init s6-raw.pt --seed 7 out=outputs/sim-av2-s8 \
#       data.train=data/sim-wide-av2-v4/train data.val=data/sim-wide-av2-v4/val \
#       optim.lr=6.0e-4 optim.warmup_steps=100 trainer.max_steps=2000 trainer.max_time=110.0 \
#       model.offroad_weight=0.5 model.offroad_margin=1.5 model.offroad_modes=probability
#   fimp pretrained export --ckpt outputs/sim-av2-s8/checkpoints/last.ckpt --weights raw --out s8-raw.pt
#   fimp train --config configs/fimp-sim-av2.yaml --init s8-raw.pt --seed 11 out=outputs/sim-av2-s10 \
#       data.train=data/sim-wide-av2-v4/train data.val=data/sim-wide-av2-v4/val \
#       optim.lr=2.0e-4 optim.warmup_steps=50 trainer.max_steps=800 \
#       model.offroad_weight=5.0 model.offroad_margin=1.5 model.offroad_modes=ranking_only
#   fimp train --config configs/fimp-sim-av2.yaml --init sim-av2 --seed 13 out=outputs/sim-av2-s11 \
#       data.train=data/sim-wide-av2-v4/train data.val=data/sim-wide-av2-v4/val \
#       optim.lr=2.0e-4 optim.warmup_steps=50 trainer.max_steps=800 model.confidence_lane_distance=true \
#       model.offroad_weight=20.0 model.offroad_margin=1.5 model.offroad_modes=ranking_only
#   (the shipped stage 10 is the EMA of the run above; stages 12 and 13 start from the previous stage's raw weights,
#   `fimp pretrained export --weights raw`, with --seed 17 / 19 and model.offroad_weight=60.0)
seed: 0
out: outputs/sim-av2
model:
  preset: small-av2
  hidden: 64
  heads: 4
  dropout: 0.0
  cls_weight: 1.0
  num_zones: 5
  top_k: 10
  loc_parametrization: delta
  lane_radius: 25.0
  future_lane_radius: 50.0
  future_lane_shift: 40.0
data:
  train: data/sim-bench-av2/train
  val: data/sim-bench-av2/val
  test: data/sim-bench-av2/test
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
  max_steps: 2300  # the shipped run: 2 500, stopped at 800 and resumed with trainer.max_steps=2300
  accelerator: cpu
  threads: 1
  val_check_interval: 500
  checkpoint_every_n_steps: 100
  log_every_n_steps: 50
  ema_decay: 0.999
