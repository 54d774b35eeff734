<!-- The simulated robot bench without the localisation node: the mock PSM, the simulated gamma
     probe and, with sim_time:=true, a /clock running `speed` times faster than real time
     (every node then uses simulated time). With lockstep:=true as well, the clock advances only
     when every participant (mock, probe, node, test nodes) has done its step, as fast as they go
     (results independent of the machine's load: src/dvrk_radioguide/ros/lockstep.py).
     Included by demo.launch; used alone by scripts/ros_evaluate.py and the rostests, which start
     the node once per episode.
     roslaunch dvrk_radioguide sim_stack.launch target:="0.02 0.01 -0.225" sim_time:=true speed:=3
     roslaunch dvrk_radioguide sim_stack.launch sim_time:=true lockstep:=true -->
<launch>
  <!-- Loopback only (docs/security.md): ROS 1 has no authentication, so the simulated bench is
       reachable from this machine alone. ROS_HOSTNAME wins over ROS_IP, so both are set; the
       master that roslaunch starts uses the caller's environment: export ROS_IP=127.0.0.1 and a
       loopback ROS_MASTER_URI before roslaunch, as `make demo` does (docs/security.md). -->
  <env name="ROS_IP" value="127.0.0.1"/>
  <env name="ROS_HOSTNAME" value="127.0.0.1"/>
  <arg name="arm" default="PSM1"/>
  <arg name="target" default="0.02 0.01 -0.225"/>
  <arg name="noise" default="paper"/>
  <arg name="seed" default="0"/>
  <arg name="sim_time" default="false"/>
  <arg name="speed" default="1.0"/>
  <arg name="lockstep" default="false"/>
  <!-- lockstep only: at most this many times real time (0: as fast as the nodes go), and the
       wall seconds after which a participant that holds the clock is dropped -->
  <arg name="max_speed" default="0"/>
  <arg name="participant_timeout" default="60"/>
  <!-- lockstep only: time stands still until these participants have joined (a test adds its own
       node), so the bench starts at the same simulated time however fast each process comes up -->
  <arg name="expect" default="/mock_psm /gamma_probe_sim"/>
  <arg name="probe_rate" default="10.0"/>
  <!-- the mock's instrument (the dVRK's tool name, as the node's ~instrument) and the simulated
       probe's model file (empty: config/probe.yaml) -->
  <arg name="instrument" default="PROGRASP_FORCEPS:420093"/>
  <arg name="probe_config" default=""/>
  <!-- the simulated source's activity relative to the paper's calibration source (empty: the
       probe's model file) -->
  <arg name="activity_scale" default=""/>
  <param name="/use_sim_time" value="$(arg sim_time)"/>
  <!-- Set before any node starts, so that each one knows it must join the lockstep (which it
       does only on simulated time). -->
  <param name="/lockstep/enabled" value="$(arg lockstep)"/>
  <node if="$(arg sim_time)" pkg="dvrk_radioguide" type="sim_clock.py" name="sim_clock" output="log">
    <param name="speed" value="$(arg speed)"/>
    <param name="lockstep" value="$(arg lockstep)"/>
    <param name="max_speed" value="$(arg max_speed)"/>
    <param name="participant_timeout" value="$(arg participant_timeout)"/>
    <param name="expect" value="$(arg expect)"/>
  </node>
  <node pkg="dvrk_radioguide" type="mock_psm.py" name="mock_psm" output="log">
    <param name="arm" value="$(arg arm)"/>
    <param name="instrument" value="$(arg instrument)"/>
  </node>
  <node pkg="dvrk_radioguide" type="gamma_probe_sim.py" name="gamma_probe_sim" output="log">
    <param name="arm" value="$(arg arm)"/>
    <param name="target" value="$(arg target)"/>
    <param name="noise" value="$(arg noise)"/>
    <param name="seed" value="$(arg seed)"/>
    <param name="rate" value="$(arg probe_rate)"/>
    <param if="$(eval probe_config != '')" name="probe_config" value="$(arg probe_config)"/>
    <param if="$(eval activity_scale != '')" name="activity_scale" type="double" value="$(arg activity_scale)"/>
  </node>
</launch>
