# The paper's configuration (section 5.1): Faster R-CNN ResNet-101 FPN with EGMNet (DT).
# Slow on CPU (see bench/model_bench.py); the other keys are as in model_default.yaml.
classes: [object]            # category names; label i = classes[i] (replace with the dataset's list)
backbone: resnet101
segnet: false                # OBJ-CDSegNet: Mask R-CNN mask branch replaces the object attention
min_size: 360                # detector input resize
max_size: 640
score_threshold: 0.5         # detections kept at inference
detections_per_image: 50
proposals: 300               # RPN proposals kept at inference (ResNet/MobileNet; tiny uses 100)
tiny_channels: [16, 32, 64, 96, 128]
tiny_fpn_channels: 64
method: egmnet_dt            # nn | enn | gmn | egmnet_fc | egmnet_dt
mu: 2.0                      # epipolar weight spread: 2.0 (sec. 5.1, fixed) or "std" (std of D, sec. 3.4)
feature_norm: l2             # node/edge features to unit length before the affinities | none (literal X1 X2^T)
edge_balance: true           # scale Me by n m / (p q) so node and edge terms weigh alike (ours)
power_iterations: 50
tau: 50.0                    # softmax temperature of L_gm
gamma: 0.5                   # matching confidence threshold
confidence: gate             # what gamma thresholds: gate = calibrated p_ij (ours, absolute) | softmax = min(row, col softmax of tau*S) | raw = S
gate_negatives: 3            # gate BCE negatives: top-k wrong candidates per matched object
position_prior: none           # ours: homography = rotation homography H = K1 R K0^-1 as a position prior at small baselines
homography_max_baseline: 0.5  # metres; larger baselines use the epipolar term alone
epipolar_norm: box_j         # D normalised by box j (paper's text) | box_i (residual lies in image 0)
normalization: none          # none (paper: no bistochastic step) | sinkhorn_dustbin (our extension)
sinkhorn_iterations: 20
sinkhorn_threshold: 0.5      # replaces gamma with sinkhorn_dustbin
train_box_jitter: 0.0        # training graphs: gt boxes jittered by N(0, this * box size) (ours)
train_false_positives: 0.0   # training graphs: mean number of injected random boxes per view (ours)
change_hidden: 64
change_head: paper           # paper (attention + distance on the RoI features) | projection (ours, issue 16: learned projection, pixels, calibrated probability)
change_dim: 128              # projection head only: width of the learned projection
change_pixels: false         # projection head only: also embed the objects' RoIAligned pixels
change_score: distance       # what change_threshold compares with: distance d in [0, 4] | probability (projection head)
change_threshold: 0.05       # changed when the change score > 0.05
margin: 0.1                  # contrastive margin tau_m
mask_threshold: 0.5          # of each object's max-normalised mask
