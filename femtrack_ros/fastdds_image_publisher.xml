<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for a process that publishes fluoroscopy images (the rig's image
  publisher, `femtrack bag play`, the live benchmark's publisher; the node too when it
  publishes overlays):
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_image_publisher.xml
  Fast DDS reads it when the process creates its first participant.

  Shared memory. On one machine Fast DDS sends through a shared-memory segment of
  its writer's process, 512 KiB by default. A 1024 x 1024 mono8 image (1 MiB) does not
  fit: measured on loopback (1 MiB images at 5 to 60 Hz, a bare subscriber: the
  transport probe, femtrack_ros.benchmarks.transport, without this profile), each image
  then arrived 13 ms after it was published, a 512 x 512 one 1 ms. With the segment
  below (16 MiB: eight 1024 x 1024 mono16 images) a 1 MiB image arrives in 1.3-2.7 ms.
  The transports are otherwise Fast DDS's builtin ones (shared memory and UDPv4,
  every interface): an image to another machine still goes over UDP.

  Heartbeat. A 1024 x 1024 image travels over UDP in ~16 fragments. When one is lost
  (a full socket queue on a busy machine), a reliable reader receives that writer's
  later images only after the repair, which waits for the writer's next heartbeat:
  every 3 s by default. Meanwhile the other view's images keep arriving, so pairs
  cannot form and the node's latency grows by seconds. A 50 ms heartbeat repairs a
  lost fragment within about two frames at 30 Hz (measured in the README's "Live").

  Every ROS QoS setting stays as the publisher gives it.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>femtrack_shared_memory</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>femtrack_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="femtrack_image_publisher_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>femtrack_shared_memory</transport_id>
        <transport_id>femtrack_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="femtrack_image_publisher" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>50000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
