<!-- The localisation node next to a real dVRK 2.2 console (no mock, no simulated probe): start
     the console and the probe driver (publishing /gamma_probe/reading) first.
     roslaunch dvrk_radioguide hybrid_localize.launch arm:=PSM1
     roslaunch gives the node no console: it then waits at its first prompt until you publish
     `rostopic pub -1 /hybrid_localize/confirm std_msgs/String yes` (once per prompt), or use
     terminal:="xterm -e" to answer in a terminal, or run `rosrun dvrk_radioguide hybrid_localize.py`. -->
<launch>
  <arg name="arm" default="PSM1"/>
  <arg name="mode" default=""/>
  <arg name="rate" default="10.0"/>
  <arg name="servo_rate" default="100.0"/>
  <arg name="config" default=""/>
  <arg name="policy" default=""/>
  <arg name="record_dir" default="$(env HOME)/.ros/dvrk_radioguide/runs"/>
  <arg name="register_target" default="false"/>
  <arg name="register_param" default="/gamma_probe_sim/target"/>
  <arg name="max_steps" default="0"/>
  <arg name="noise" default=""/>  <!-- the controller's belief: paper|poisson|none; empty: poisson for the Bayesian modes (the default mode, bayes), the probe file's for the paper's -->
  <arg name="retract_mm" default="20.0"/>
  <arg name="terminal" default=""/>
  <arg name="dry_run" default="false"/>  <!-- compute and publish everything, never command the arm (it must be ENABLED and homed) -->
  <node pkg="dvrk_radioguide" type="hybrid_localize.py" name="hybrid_localize" output="screen" required="true"
        launch-prefix="$(arg terminal)">
    <param name="arm" value="$(arg arm)"/>
    <param if="$(eval mode != '')" name="mode" value="$(arg mode)"/>
    <param name="rate" value="$(arg rate)"/>
    <param name="servo_rate" value="$(arg servo_rate)"/>
    <param name="config" value="$(arg config)"/>
    <param name="policy" value="$(arg policy)"/>
    <param name="record_dir" value="$(arg record_dir)"/>
    <param name="register_target" value="$(arg register_target)"/>
    <param name="register_param" value="$(arg register_param)"/>
    <param name="max_steps" value="$(arg max_steps)"/>
    <param if="$(eval noise != '')" name="noise" value="$(arg noise)"/>
    <param name="retract_mm" value="$(arg retract_mm)"/>
    <param name="auto_confirm" value="false"/>
    <param name="dry_run" value="$(arg dry_run)"/>
  </node>
</launch>
