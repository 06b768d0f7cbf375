<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the arc_servo graph (the launcher, every node via
  common.ros_env_defaults, and scripts/env.sh point FASTDDS_DEFAULT_PROFILES_FILE here
  unless it is already set).

  Reliable writers repair a lost sample only after a heartbeat, and Fast DDS's default
  heartbeat period is 3 s. Readers deliver in order, so everything behind the lost sample
  waits: in lockstep the recorder (which paces the plant) lost ~35 samples per topic and
  the whole loop stood still for 2 s (a 10 s run at 1.1-1.5x instead of 2.5x). 50 ms
  bounds that wait; the cost is a heartbeat per writer and reader every 50 ms while
  samples are unacknowledged.

  nack_supression_duration: after each sample sent to a reliable reader (the recorder) a
  reliable writer arms a timer for this time, and Fast DDS's default 0 fires it at once:
  the writer's event thread woke for every sample and took the writer's lock against the
  publishing thread (~5,000 wake-ups a second in plant_sim, ~45 us of CPU per publish in
  a two-process micro-benchmark, a reliable reader then costing what a best-effort one
  does). At 10 ms it fires at most 100 times a second per reader; the price is that a
  NACK for a sample sent less than 10 ms before is ignored, so a lost sample's repair
  can wait for one heartbeat more (docs/benchmarks.md, "Fast DDS's nack suppression").
  ROS QoS (reliability, history, depth, durability) still comes from the nodes.

  initialAnnouncements: a participant announces itself (SPDP) this many times at this
  period when it is created, then every 3 s. A participant created after another's
  announcements had ended learnt of it only from its next periodic one: with Fast DDS's
  default 5 at 100 ms, six participants created 0.15 s apart were all matched only
  2.6-3.1 s after the last one was created, and in 2 of 20 ros2_control runs with a
  simulated robot (six participants) one node missed two others for the whole run
  although the launcher's monitor saw the whole graph (a bag without states). 50 at
  100 ms covers a graph whose processes come up within 5 s: 0.06-0.17 s in the same
  probe (docs/node_graph.md, "Start").
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="arc_servo_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <initialAnnouncements>
              <count>50</count>
              <period>
                <sec>0</sec>
                <nanosec>100000000</nanosec>
              </period>
            </initialAnnouncements>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
    <data_writer profile_name="arc_servo_default_writer" is_default_profile="true">
      <times>
        <heartbeat_period>
          <sec>0</sec>
          <nanosec>50000000</nanosec>
        </heartbeat_period>
        <nack_supression_duration>
          <sec>0</sec>
          <nanosec>10000000</nanosec>
        </nack_supression_duration>
      </times>
    </data_writer>
  </profiles>
</dds>
