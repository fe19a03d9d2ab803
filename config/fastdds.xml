<?xml version="1.0" encoding="UTF-8"?>
<!--
  FastDDS profile for every process of skipvla_ros (set by skipvla_ros/rosenv.py through
  FASTRTPS_DEFAULT_PROFILES_FILE). Measured on a 2-core machine: the default shared-memory transport
  dropped about 30 % of 1 MB best-effort samples at 30 Hz; this one (32 MiB SHM segments plus UDPv4 on
  127.0.0.1, builtin transports off) dropped none, 6.5 ms mean / 12 ms p99 for 640x480 rgb8 at 30 Hz.
  On a robot whose nodes run on more than one computer, replace the UDP whitelist with that network.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>skipvla_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
        <maxMessageSize>33554432</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>skipvla_udp_local</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="skipvla_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>skipvla_shm</transport_id>
          <transport_id>skipvla_udp_local</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
