# The shipped default model (objcd_ros/models/default.safetensors): ImageNet MobileNetV2 FPN
# (chosen by the backbone A/B in docs/results.md), native 512x256 input, EGMNet (DT) with the
# calibrated match gate and the rotation-homography prior. Town 1 for training, town 2 held out.
# Data (benchmark v2, rendered once; paths below are relative to this file):
#   objcd synth --out runs/v2/train   --pairs 2000 --town 1 --seed 1
#   objcd synth --out runs/v2/val     --pairs 96   --town 1 --seed 3 --start 50000
#   objcd synth --out runs/v2/heldout --pairs 400  --town 2 --seed 2 --start 100000   (evaluation only)
# Run:   objcd train --config config/train/default.yaml --out runs/default [--resume]
# Ship:  objcd export-model runs/default --out objcd_ros/models/ --calibrate runs/v2/val
# Eval:  objcd eval --data runs/v2/heldout --weights objcd_ros/models/default.safetensors --out runs/eval
model: ../model_default.yaml
model_overrides:
  backbone: mobilenet_v2_imagenet
  min_size: 256
  max_size: 512
  score_threshold: 0.3
  position_prior: homography
  train_box_jitter: 0.05
  train_false_positives: 1.0
train_data: ../../runs/v2/train
val_data: ../../runs/v2/val
steps: 6000
lr_detector: 0.0002       # paper: 1e-3 (Adam); from an ImageNet start 1e-3 undid the RPN (loss rose after step 300)
batch_size: 2
warmup_steps: 100
detector_warmup_steps: 100000   # matching / change losses never reach the detector (they raised its losses when ramped in at step 150-300)
ramp_steps: 0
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
