# Backbone A/B (issue 8): the same budget of wall time for tiny, on v1 data (town 1 -> town 2).
model: ../model_default.yaml
model_overrides:
  backbone: tiny
  min_size: 256                # native 512x256: no upsampling
  max_size: 512
  score_threshold: 0.3
  train_box_jitter: 0.05
  train_false_positives: 1.0
train_data: ../../runs/v1/train
val_data: ../../runs/v1/val
steps: 100000
max_minutes: 6
batch_size: 2
warmup_steps: 50
detector_warmup_steps: 200
ramp_steps: 200
grad_clip: 10.0
checkpoint_every: 1000
checkpoint_minutes: 3
log_every: 10
val_pairs: 32
calibrate_gate: false
seed: 0
threads: 1
