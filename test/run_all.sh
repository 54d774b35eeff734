#!/usr/bin/env bash
# `make test`: pytest for the pure core and the scripts, then every rostest. Exits non-zero
# when anything fails; the last line counts all tests: `total: N passed, N failed`.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
source "$ROOT/build/catkin_ws/devel/setup.bash"   # before set -u: ROS's profile scripts need unset vars
set -u
export ROS_HOSTNAME=localhost DVRK_RADIOGUIDE_REQUIRE_ROS=1
unset ROS_IP
cd "$ROOT"
mkdir -p build/test_results
start=$(date +%s)

# The rostests on the lockstep clock give the same results however busy the machine is, so they
# run beside pytest (their output follows pytest's); the wall-clock rostests and the net-test,
# which are about real time, run afterwards with nothing else of this suite running.
python3 test/run_rostests.py --clock lockstep > build/test_results/rostest_lockstep.log 2>&1 &
lockstep_pid=$!

python3 -m pytest -q -p no:cacheprovider test --junitxml=build/test_results/pytest.xml ${PYTEST_ARGS:-} 2>&1 | tee build/test_results/pytest.log
py_status=${PIPESTATUS[0]}
py_passed=$(tail -3 build/test_results/pytest.log | grep -Eo '[0-9]+ passed' | awk '{s+=$1} END {print s+0}')
py_failed=$(tail -3 build/test_results/pytest.log | grep -Eo '[0-9]+ (failed|errors?)' | awk '{s+=$1} END {print s+0}')
if [ "$py_status" != 0 ] && [ "${py_failed:-0}" = 0 ]; then py_failed=1; fi

wait "$lockstep_pid"
lockstep_status=$?
cat build/test_results/rostest_lockstep.log
python3 test/run_rostests.py --clock wall 2>&1 | tee build/test_results/rostest_wall.log
wall_status=${PIPESTATUS[0]}
ros_passed=0
ros_failed=0
for log in rostest_lockstep rostest_wall; do
  line=$(tail -1 "build/test_results/$log.log")
  ros_passed=$(( ros_passed + $(echo "$line" | grep -Eo '[0-9]+ passed' | grep -Eo '[0-9]+' || echo 0) ))
  ros_failed=$(( ros_failed + $(echo "$line" | grep -Eo '[0-9]+ failed' | grep -Eo '[0-9]+' || echo 1) ))
done
ros_status=0
if [ "$lockstep_status" != 0 ] || [ "$wall_status" != 0 ]; then
  ros_status=1
  if [ "$ros_failed" = 0 ]; then ros_failed=1; fi
fi

# --- network test (test/net/run_net_test.sh, docs/security.md), counted with the rostests. It
# needs root and `ip netns`: where it cannot run, one line says why and it is skipped.
if net_why=$(bash test/net/run_net_test.sh --can-run 2>&1); then
  bash test/net/run_net_test.sh 2>&1 | tee build/test_results/net_test.log
  if [ "${PIPESTATUS[0]}" = 0 ]; then ros_passed=$(( ${ros_passed:-0} + 1 )); else ros_failed=$(( ${ros_failed:-0} + 1 )); ros_status=1; fi
else
  echo "net-test skipped: $net_why"
fi
# --- end of the network test

echo "make test took $(( $(date +%s) - start )) s"
echo "total: $(( ${py_passed:-0} + ${ros_passed:-0} )) passed, $(( ${py_failed:-0} + ${ros_failed:-0} )) failed"
[ "$py_status" = 0 ] && [ "$ros_status" = 0 ]
