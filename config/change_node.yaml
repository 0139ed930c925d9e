# Parameters of change_node (objcd_ros). Every parameter, its range and whether it
# can change at run time: the table in docs/node.md, or objcd_ros/pipeline/params.py.
#   ros2 run objcd_ros change_node --ros-args --params-file config/change_node.yaml
change_node:
  ros__parameters:
    autostart: true
    model_path: ""              # "" = the shipped default model (objcd_ros/models/default.*)
    model_config: ""
    threads: 0                  # torch CPU threads, 0 = torch default
    device: cpu
    method: ""                  # "" = the model's own; nn | enn | gmn | egmnet_fc | egmnet_dt
    gamma: -1.0                 # -1 = the model's own (chosen on validation data by objcd tune)
    change_threshold: -1.0      # -1 = the model's own
    epipolar_mu: 2.0            # 0 = std of D
    score_threshold: -1.0       # -1 = the model's own
    max_objects: 50
    detection_source: model     # model | external
    class_map: ""               # external: their class_id -> ours, file or "2=car,9=traffic_light" (docs/real-data.md)
    map_bag: ""
    map_image_topic: /map/camera/image_raw
    map_camera_info_topic: /map/camera/camera_info
    map_pose_topic: /map/camera/pose
    map_detections_topic: ""
    map_db: ""                 # object map store (MAP.db or postgresql:// URL); empty = off
    map_db_write: false        # append this node's evidence to map_db
    map_db_batch_frames: 10
    map_db_queue_batches: 4
    map_max_landmarks: 200000
    map_params: ""             # the map's thresholds from a YAML file (docs/map.md); empty = defaults
    map_frame: ""              # empty = the live pose's frame_id
    keyframe_capacity: 200
    keyframe_memory_mb: 2048     # about 1 MiB per 640x360 keyframe + 20 kB per object
    keyframe_max_distance_m: 10.0
    keyframe_max_angle_deg: 45.0
    f_estimation: true
    f_feature: rootsift
    f_scale: 0.5
    f_max_features: 2000
    visibility: true
    visibility_near_m: 1.0
    visibility_far_m: 80.0
    input_transport: raw        # raw | compressed
    use_camera_info: true
    use_pose: true
    sync_tolerance_s: 0.02
    sync_timeout_s: 0.5
    input_reliability: best_effort
    input_depth: 5
    output_reliability: reliable
    output_depth: 5
    queue_size: 1
    publish_debug_image: true   # debug_image (rgb8) and debug_image/compressed (JPEG), rendered only while subscribed
    debug_jpeg_quality: 80
    max_image_pixels: 8294400   # 3840x2160; larger frames are refused (docs/robustness.md)
    max_chunk_bytes: 67108864   # 64 MiB; larger MCAP chunks / messages of map_bag are skipped
    diagnostics_period_s: 1.0
    no_image_warn_s: 5.0        # 0 = never warn about a silent camera
