<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for multi-MB PointCloud2 streams on one host (the LiDAR driver, skd_detector
  and skd_registration on the same computer). Fast DDS's default shared-memory segment is 512 KB
  per participant: a 2 MB cloud is sent as ~32 fragments of 64 KB through it, and once the
  segment runs short, fragments are overwritten before the reader has them. A reliable reader
  then waits for repairs and loses whole clouds: with the default a 10 Hz KITTI stream fell from
  10 Hz to ~7-8 Hz received after 150-210 s (docs/benchmarks.md). A 32 MB segment holds every
  fragment in flight. UDP (other hosts, discovery) gets 4 MB socket buffers (the kernel caps them
  at net.core.rmem_max / wmem_max).

  Use it for the publisher of the clouds (your driver) and for our nodes:
    export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>skd_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>skd_udp_large</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="skd_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>skd_shm_large</transport_id>
        <transport_id>skd_udp_large</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
