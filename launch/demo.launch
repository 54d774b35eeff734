<!-- make demo: until the localisation node exists, the demo is the robot bench (bench.launch). -->
<launch>
  <arg name="arm" default="PSM1"/>
  <arg name="target" default="0.02 0.01 -0.225"/>
  <arg name="noise" default="paper"/>
  <arg name="speed" default="0.01"/>
  <node pkg="dvrk_radioguide" type="mock_psm.py" name="mock_psm" output="log">
    <param name="arm" value="$(arg arm)"/>
  </node>
  <node pkg="dvrk_radioguide" type="gamma_probe_sim.py" name="gamma_probe_sim" output="log">
    <param name="arm" value="$(arg arm)"/>
    <param name="target" value="$(arg target)"/>
    <param name="noise" value="$(arg noise)"/>
  </node>
  <node pkg="dvrk_radioguide" type="scripted_approach.py" name="scripted_approach" output="screen" required="true">
    <param name="arm" value="$(arg arm)"/>
    <param name="target" value="$(arg target)"/>
    <param name="speed" value="$(arg speed)"/>
    <param name="auto_confirm" value="true"/>
  </node>
</launch>
