<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for image pipelines (README "change_node": large images over Fast DDS).
     A reliable sample lost next to a large image is repaired at the writer's heartbeat; Fast DDS'
     default period is 3 s, which stalls the whole topic (in-order delivery) that long. 50 ms here.
     Use for the camera driver / map server and the node:
       export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/objcd_ros/config/fastdds_large_images.xml
       export FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="objcd_large_images_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
