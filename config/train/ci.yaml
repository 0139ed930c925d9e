# CI smoke training (about a minute on 2 cores): a small tiny model on 24 synthetic
# pairs at 256x128, rendered once into RUN_DIR/data. Not a useful model.
model: ../model_default.yaml
model_overrides:
  min_size: 128
  max_size: 256
  tiny_channels: [8, 16, 24, 32, 48]
  tiny_fpn_channels: 32
  change_hidden: 16
  score_threshold: 0.05
  train_box_jitter: 0.05
  train_false_positives: 1.0
train_data: {pairs: 24, seed: 11, sets: "1,2,3,4", size: 256x128, town: 1}
val_data: {pairs: 8, seed: 12, sets: "1,2,3,4", size: 256x128, town: 2}
steps: 60
batch_size: 2
warmup_steps: 10
detector_warmup_steps: 10
ramp_steps: 10
grad_clip: 10.0
checkpoint_every: 30
checkpoint_minutes: 10
log_every: 5
val_pairs: 8
seed: 0
threads: 1
