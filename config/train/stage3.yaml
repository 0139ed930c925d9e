# Stage 3 of the shipped default model: continues from the committed weights (stage 2,
# step 3250) with a fresh optimizer and a cosine LR decay to 5 % so the run ends at a low LR.
# Same model and data as default.yaml (regenerate the data with the commands there).
# Run:   objcd train --config config/train/stage3.yaml --out runs/stage3 --init objcd_ros/models/default.safetensors
# Ship:  objcd export-model runs/stage3 --out objcd_ros/models/ --calibrate runs/v2/val --calibrate-pairs 48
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
steps: 6600
max_minutes: 110          # one session's training budget; --resume continues
lr_detector: 0.0002       # paper: 1e-3 (Adam); from an ImageNet start 1e-3 undid the RPN (loss rose after step 300)
batch_size: 2
warmup_steps: 100
lr_schedule: cosine
lr_min_factor: 0.05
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
seed: 3                   # another data order than stages 1-2
threads: 2
