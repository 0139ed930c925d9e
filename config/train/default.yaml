# The shipped default model (objcd_ros/models/default.safetensors): ImageNet MobileNetV2 FPN
# (chosen by the backbone A/B in docs/results.md), native 512x256 input, EGMNet (DT) with the
# calibrated match gate and the rotation-homography prior. Town 1 for training, town 2 held out.
# Run:   objcd train --config config/train/default.yaml --out runs/default [--resume]
# Ship:  objcd export-model runs/default --out objcd_ros/models/ --calibrate runs/default/data/val
model: ../model_default.yaml
model_overrides:
  backbone: mobilenet_v2_imagenet
  min_size: 256
  max_size: 512
  score_threshold: 0.3
  position_prior: homography
  train_box_jitter: 0.05
  train_false_positives: 1.0
train_data: {pairs: 2000, seed: 1, sets: "1,2,3,4", size: 512x256, town: 1}
val_data: {pairs: 96, seed: 2, sets: "1,2,3,4", size: 512x256, town: 2, start: 100000}
steps: 6000
batch_size: 2
warmup_steps: 100
detector_warmup_steps: 300
ramp_steps: 300
grad_clip: 10.0
checkpoint_every: 250
checkpoint_minutes: 5
keep_checkpoints: 3
log_every: 10
val_every: 0
val_pairs: 48
calibrate_gate: true
seed: 0
threads: 2
