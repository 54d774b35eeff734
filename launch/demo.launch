<!-- `make demo`. Until the localisation node exists, the demo is the robot bench: the mock PSM,
     the simulated probe and a scripted approach that prints the CPS (bench.launch). -->
<launch>
  <arg name="arm" default="PSM1"/>
  <arg name="target" default="0.02 0.01 -0.225"/>
  <arg name="noise" default="paper"/>
  <arg name="speed" default="0.01"/>
  <include file="$(find dvrk_radioguide)/launch/bench.launch" pass_all_args="true"/>
</launch>
