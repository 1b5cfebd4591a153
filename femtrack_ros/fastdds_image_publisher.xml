<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for the process that publishes the fluoroscopy images (the rig's
  image publisher, `femtrack bag play`, the live benchmark's publisher):
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_image_publisher.xml

  A 1024 x 1024 image travels in ~16 fragments. When one is lost (a full socket or
  shared-memory queue on a busy machine), a reliable reader receives that writer's
  later images only after the repair, which waits for the writer's next heartbeat:
  every 3 s by default. Meanwhile the other view's images keep arriving, so pairs
  cannot form and the node's latency grows by seconds. A 50 ms heartbeat repairs a
  lost fragment within about two frames at 30 Hz (measured in the README's "Live").
  Only the writers' heartbeat period is set; every ROS QoS setting stays as given.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="femtrack_image_publisher" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>50000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
