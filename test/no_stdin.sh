#!/usr/bin/env bash
# launch-prefix of the rostests: run the node with stdin closed to a console (as roslaunch from a
# desktop launcher or a service would), whatever terminal the test runner was started from.
exec "$@" < /dev/null
