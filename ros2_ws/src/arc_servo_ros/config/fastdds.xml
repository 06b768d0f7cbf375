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

  Participant announcements stay at Fast DDS's defaults (5 at 100 ms, then every 3 s),
  although a participant created after another's initial announcements learns of it only
  from the next periodic one: 50 initial announcements made a graph match at once, but a
  node hung in a clean-clone CI run in a Fast DDS deadlock of that announcement's timer
  (the event thread in PDP::set_next_announcement_interval waiting for the PDP mutex, held
  by a receive thread that removed a departing peer and waited for the event thread); the
  nodes' start gate waits for late matches instead (docs/node_graph.md, "Start").
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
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
