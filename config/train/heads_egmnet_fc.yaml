# Per-method matching heads for `objcd eval` (the paper evaluates each method with weights
# trained for it): the shipped model's detector frozen (train_detector: false), its object
# attention, graph-matching and change heads fine-tuned with method egmnet_fc.
# Run:   objcd train --config config/train/heads_egmnet_fc.yaml --out runs/heads_egmnet_fc --init objcd_ros/models/default.safetensors
# Ship:  objcd export-model runs/heads_egmnet_fc --out runs/models_egmnet_fc/ --calibrate runs/v2/val --calibrate-pairs 48
model: ../model_default.yaml
model_overrides:
  backbone: mobilenet_v2_imagenet
  min_size: 256
  max_size: 512
  score_threshold: 0.3
  position_prior: homography
  method: egmnet_fc
  train_box_jitter: 0.05
  train_false_positives: 1.0
train_data: ../../runs/v2/train
val_data: ../../runs/v2/val
steps: 800
max_minutes: 11            # both runs side by side in one session; --resume continues past it
lr_detector: 0.0002       # object attention only (the detector is frozen)
batch_size: 2
warmup_steps: 100
lr_schedule: cosine
lr_min_factor: 0.05
train_detector: false
detector_warmup_steps: 100000
ramp_steps: 0
grad_clip: 10.0
checkpoint_every: 250
checkpoint_minutes: 5
keep_checkpoints: 3
log_every: 10
val_every: 0
val_pairs: 48
calibrate_gate: true
seed: 3
threads: 1               # the two head runs go side by side
