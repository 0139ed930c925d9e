# Stage 4 (issue 16 item 2): the detector's heads at the node's resolution. Continues from the
# shipped weights; only the RPN and the box head learn (backbone + FPN frozen, so the matching and
# change features of given boxes stay exactly the shipped ones: attention, gate, matcher and the
# projection change head need no retraining). Multi-scale: each image at a random short side of
# 224-360 px, on town-1 pairs rendered at 512x256 and at 640x360 (the node's and synth-bag's size).
# Data (seeds fixed):
#   objcd synth --out runs/v2/train    --pairs 2000 --town 1 --seed 1
#   objcd synth --out runs/v2/train640 --pairs 1000 --town 1 --seed 11 --start 200000 --size 640x360
#   objcd synth --out runs/v2/val      --pairs 96   --town 1 --seed 3  --start 50000
# Run:   objcd train --config config/train/stage4_det.yaml --out runs/stage4 --init objcd_ros/models/default.safetensors
#        (--resume continues from the latest checkpoint)
# Ship:  objcd export-model runs/stage4 --out objcd_ros/models/ (then the --set line of the model's settings)
model: ../../objcd_ros/models/default.yaml   # the shipped model's own config (same architecture and settings)
train_data:
- ../../runs/v2/train
- ../../runs/v2/train640
val_data: ../../runs/v2/val
train_min_sizes: [224, 256, 288, 320, 360]
train_max_size: 640
trainable:
- detector.rcnn.rpn.
- detector.rcnn.roi_heads.
steps: 650
max_minutes: 55           # the session's budget; --resume continues
lr_detector: 0.0003
batch_size: 2
warmup_steps: 50
lr_schedule: cosine
lr_min_factor: 0.05
detector_warmup_steps: 100000   # matching / change losses never reach the detector
ramp_steps: 0
grad_clip: 10.0
checkpoint_every: 100
checkpoint_minutes: 5
keep_checkpoints: 3
log_every: 10
val_every: 0
val_pairs: 16
calibrate_gate: false     # the gate's features are the shipped ones (frozen backbone)
seed: 4
threads: 1
