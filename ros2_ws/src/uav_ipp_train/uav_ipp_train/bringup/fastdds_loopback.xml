<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS on the loopback interface only: what every process of a simulated mission, the tests, the
  demo and the benchmarks runs with (uav_ipp_train/bringup/loopback.py; scripts/env.sh).

  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST alone announces only to 127.0.0.1, but rmw_fastrtps (Jazzy)
  then adds a UDPv4 transport of its own with no interface list, so the participant's discovery and
  data ports listen on every interface and a peer elsewhere could reach them. This profile's UDPv4
  transport, listed first, binds those ports on 127.0.0.1; the rmw's own transport then keeps only its
  send sockets (ephemeral ports, which Fast DDS never reads) and sends to loopback peers only. Shared
  memory stays as in Fast DDS's defaults. A mission across hosts (SUBNET) must not use this file.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>uav_ipp_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>uav_ipp_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="uav_ipp_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>uav_ipp_loopback_udp</transport_id>
        <transport_id>uav_ipp_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
