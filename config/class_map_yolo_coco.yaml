# class_map for a COCO-80 detector (yolo_ros, Isaac ROS YOLOv8 / RT-DETR, Ultralytics):
# their hypothesis.class_id -> our category (objcd_ros.data.CATEGORIES).
# Both the 0-based COCO index (what Isaac ROS' YOLOv8 decoder puts in class_id) and the
# class name (what yolo_ros-style nodes publish) are listed, so either kind works.
# A class id not listed here (airplane, dog, ...) is dropped and counted in the node's
# diagnostics as unmapped_class_detections; set `unmapped: keep` to pass it through.
#   change_node --ros-args -p detection_source:=external \
#       -p class_map:=$(pwd)/config/class_map_yolo_coco.yaml
unmapped: drop
class_map:
  "0": pedestrian        # person
  "2": car
  "5": car               # bus (our street model has no bus class)
  "7": car               # truck
  "9": traffic_light
  "11": traffic_sign     # stop sign
  "13": bench
  person: pedestrian
  car: car
  bus: car
  truck: car
  traffic light: traffic_light
  stop sign: traffic_sign
  bench: bench
