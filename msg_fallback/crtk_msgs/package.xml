<?xml version="1.0"?>
<!-- Stand-in for crtk_msgs 1.1.0, used only where the workspace has no crtk_msgs.
     The Makefile copies this folder into its workspace (without CATKIN_IGNORE).
     Only the two messages this project speaks are defined; their md5sums match dVRK 2.2's. -->
<package format="3">
  <name>crtk_msgs</name>
  <version>1.1.0</version>
  <description>Subset of crtk_msgs (OperatingState, StringStamped) for dvrk_radioguide.</description>
  <maintainer email="dev@dvrk-radioguide.local">dvrk_radioguide developers</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <build_depend>message_generation</build_depend>
  <depend>std_msgs</depend>
  <exec_depend>message_runtime</exec_depend>
</package>
