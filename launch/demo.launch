<!-- `make demo`: the localisation node against the mock PSM and the simulated gamma probe.
     Ends when the node ends (required). The node's record folder (summary.json, run.bag,
     report.png) goes under record_dir.
     roslaunch dvrk_radioguide demo.launch target:="0.02 0.01 -0.225" mode:=scan noise:=paper auto_confirm:=true
     Arguments: target (x y z, m, PSM1 base frame), activity_scale (the simulated source's
     activity, x the paper's check source), mode (bayes|hybrid_bayes|hybrid|scan|drl;
     empty: the node's default, bayes), noise (poisson: a probe counting photons, the default;
     paper: the paper's near-noiseless setting, for its modes), auto_confirm (answer every prompt yes: only on the mock), rate (decisions, Hz),
     rviz (open config/radioguide.rviz), record_dir, noise, sim_time + speed (simulated time,
     `speed` x real time), lockstep (with sim_time: time advances when every node has done its
     step, at most max_speed x real time, 0: as fast as they go), max_steps (0: the evaluation's caps), probe_rate (simulated probe
     readings per second, default: rate), dry_run (compute and publish, never command the arm). -->
<launch>
  <!-- Loopback only (docs/security.md): ROS 1 has no authentication, so the simulated bench is
       reachable from this machine alone. ROS_HOSTNAME wins over ROS_IP, so both are set; the
       master that roslaunch starts uses the caller's environment: export ROS_IP=127.0.0.1 and a
       loopback ROS_MASTER_URI before roslaunch, as `make demo` does (docs/security.md). -->
  <env name="ROS_IP" value="127.0.0.1"/>
  <env name="ROS_HOSTNAME" value="127.0.0.1"/>
  <arg name="arm" default="PSM1"/>
  <!-- The default source: the episodes' nominal target (45 mm from the start tip, 30 deg off its
       axis), four times the paper's Co-57 check source: with Poisson counting the node's default
       mode (bayes) localises it in 31 of 32 seeded evaluation runs within 120 s of probe time,
       median 9 s (docs/results_poisson.md). activity_scale:=1 is the check source itself. -->
  <arg name="target" default="0.0225 0.0 -0.1849"/>
  <arg name="activity_scale" default="4"/>
  <arg name="mode" default=""/>
  <arg name="auto_confirm" default="false"/>
  <arg name="rate" default="10.0"/>
  <arg name="rviz" default="false"/>
  <arg name="record_dir" default="$(env HOME)/.ros/dvrk_radioguide/runs"/>
  <arg name="noise" default="poisson"/>
  <arg name="sim_time" default="false"/>
  <arg name="speed" default="1.0"/>
  <arg name="lockstep" default="false"/>
  <arg name="max_speed" default="0"/>
  <arg name="max_steps" default="0"/>
  <arg name="retract_mm" default="20.0"/>
  <arg name="probe_rate" default="$(arg rate)"/>
  <arg name="dry_run" default="false"/>
  <include file="$(find dvrk_radioguide)/launch/sim_stack.launch">
    <arg name="arm" value="$(arg arm)"/>
    <arg name="target" value="$(arg target)"/>
    <arg name="noise" value="$(arg noise)"/>
    <arg name="activity_scale" value="$(arg activity_scale)"/>
    <arg name="sim_time" value="$(arg sim_time)"/>
    <arg name="speed" value="$(arg speed)"/>
    <arg name="lockstep" value="$(arg lockstep)"/>
    <arg name="max_speed" value="$(arg max_speed)"/>
    <arg name="probe_rate" value="$(arg probe_rate)"/>
  </include>
  <node pkg="dvrk_radioguide" type="hybrid_localize.py" name="hybrid_localize" output="screen" required="true">
    <param name="arm" value="$(arg arm)"/>
    <param if="$(eval mode != '')" name="mode" value="$(arg mode)"/>
    <param name="auto_confirm" value="$(arg auto_confirm)"/>
    <param name="rate" value="$(arg rate)"/>
    <param name="record_dir" value="$(arg record_dir)"/>
    <param name="noise" value="$(arg noise)"/>
    <param name="max_steps" value="$(arg max_steps)"/>
    <param name="retract_mm" value="$(arg retract_mm)"/>
    <param name="dry_run" value="$(arg dry_run)"/>
  </node>
  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find dvrk_radioguide)/config/radioguide.rviz"/>
</launch>
