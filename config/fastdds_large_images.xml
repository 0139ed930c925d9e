<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for image pipelines on one machine (docs/node.md: large images
     over Fast DDS; docs/replay.md: the demo).
     1. Shared memory: the default segment (about 0.5 MB) is smaller than one 640x360 bgr8
        image (0.7 MB), so such images fall back to UDP, where best-effort (sensor data)
        subscribers lose most of them. 16 MB segments keep them in shared memory (UDP stays
        for everything else and other hosts).
     2. A reliable sample lost next to a large image is repaired at the writer's heartbeat;
        Fast DDS' default period is 3 s, which stalls the whole topic (in-order delivery)
        that long. 50 ms here.
     Use for the camera driver / player / map server and the node:
       export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/objcd_ros/config/fastdds_large_images.xml
     (scripts/demo sets it). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>objcd_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>objcd_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="objcd_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>objcd_shm</transport_id>
        <transport_id>objcd_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="objcd_large_images_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
