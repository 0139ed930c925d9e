<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS participant profile for camera-sized messages on one machine: the default
     shared-memory segment (about 0.5 MB) is smaller than one 640x360 bgr8 image (0.7 MB),
     so such images fall back to UDP, where best-effort (sensor data) subscribers lose most
     of them. A 16 MB segment keeps them in shared memory. Use with
       export FASTDDS_DEFAULT_PROFILES_FILE=config/fastdds_large_images.xml
     in every process (scripts/demo sets it). -->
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
</profiles>
