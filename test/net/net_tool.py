#!/usr/bin/env python3
"""The measurements of test/net/run_net_test.sh (``make net-test``, docs/security.md).

Each subcommand runs inside one network namespace (``ip netns exec``) and exits non-zero when
what it measured is not what ``--expect`` says, so the shell script only checks exit statuses.

  net_tool.py ports --out FILE                 TCP ports this namespace listens on beyond loopback
  net_tool.py probe HOST PORTS_FILE --expect open|closed
                                               connect to each port from here
  net_tool.py arm-state                        the arm's operating state (the mock is up)
  net_tool.py arm-watch --ready F --until F --expect unchanged|commanded
                                               do the intruder's commands reach the arm?
  net_tool.py intrude --aim FILE               what a third host can do: servo_jp and a 'disable'
  net_tool.py summary SUMMARY --target X Y Z   the node's run: localised (declared, or the tip at the source)?
"""
import argparse
import json
import socket
import subprocess
import sys
import threading
import time

#: The intruder's servo_jp moves the first joint (outer yaw) by this much: small enough for the
#: mock to follow without a tracking fault, far above the joints' noise (the mock has none).
INTRUDER_OFFSET_RAD = 0.05


def listening_ports():
    """(port, address, process) of every TCP listener that is not on loopback only (ss -ltnp)."""
    out = subprocess.run(["ss", "-ltnpH"], check=True, stdout=subprocess.PIPE,
                         universal_newlines=True).stdout
    found = {}
    for line in out.splitlines():
        cols = line.split()
        if len(cols) < 4:
            continue
        local = cols[3]
        address, _, port = local.rpartition(":")
        address = address.strip("[]").split("%")[0]
        if address.startswith("127.") or address == "::1":
            continue  # unreachable from another host whatever the firewall does
        process = "?"
        if len(cols) > 5 and '"' in cols[5]:
            process = cols[5].split('"')[1]
        found[int(port)] = {"port": int(port), "address": address, "process": process}
    return [found[p] for p in sorted(found)]


def cmd_ports(args):
    ports = listening_ports()
    with open(args.out, "w") as f:
        json.dump(ports, f)
    print("  %s listens on %d port(s): %s" % (args.label, len(ports), ", ".join(
        "%d (%s, %s)" % (p["port"], p["process"], p["address"]) for p in ports)))
    return 0 if ports else 1


def try_connect(host, port, timeout):
    try:
        socket.create_connection((host, port), timeout).close()
        return "open"
    except socket.timeout:
        return "no answer"
    except ConnectionRefusedError:
        return "refused"
    except OSError as exc:
        return "error: %s" % exc.strerror


def cmd_probe(args):
    with open(args.ports_file) as f:
        ports = [p["port"] for p in json.load(f)]
    results = {}

    def run(port):
        results[port] = try_connect(args.host, port, args.timeout)

    # In parallel: a dropped SYN costs the whole timeout, once per port otherwise.
    threads = [threading.Thread(target=run, args=(p,)) for p in ports]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wrong = [p for p in ports if (results[p] == "open") != (args.expect == "open")]
    print("  %s -> %s: %s  [expect %s: %s]" % (
        args.label, args.host, ", ".join("%d %s" % (p, results[p]) for p in ports), args.expect,
        "ok" if ports and not wrong else "WRONG for %s" % wrong))
    return 0 if ports and not wrong else 1


def _init_ros(name):
    import rospy
    rospy.init_node(name, anonymous=True, disable_signals=True)
    return rospy


def cmd_arm_state(args):
    rospy = _init_ros("net_test_observer")
    from dvrk_radioguide.ros.crtk import OperatingState
    state = rospy.wait_for_message("/%s/operating_state" % args.arm, OperatingState, timeout=args.timeout)
    print("  arm: %s, homed %s" % (state.state, bool(state.is_homed)))
    return 0


def cmd_arm_watch(args):
    """Watch the arm from the robot's side while the intruder runs: its own report proves nothing.

    Writes the arm's state and joints to ``--ready`` once both are known (the intruder aims its
    servo_jp from them), then records every operating_state and how far the first joint gets
    from where it was, until ``--until`` exists (the intruder has ended) and 2 s more for
    messages still on their way. The mock publishes no joints while DISABLED, so the motion
    has to be seen as it happens, before the intruder's 'disable'.
    """
    import os

    rospy = _init_ros("net_test_observer")
    from sensor_msgs.msg import JointState

    from dvrk_radioguide.ros.crtk import OperatingState
    ns = "/%s/" % args.arm
    lock = threading.Lock()
    seen = {"states": [], "q0": None, "moved": 0.0}

    def on_state(msg):
        with lock:
            seen["states"].append(msg.state)

    def on_joints(msg):
        with lock:
            if not msg.position:
                return
            if seen["q0"] is None:
                seen["q0"] = list(msg.position)
            seen["moved"] = max(seen["moved"], abs(msg.position[0] - seen["q0"][0]))

    rospy.Subscriber(ns + "operating_state", OperatingState, on_state, queue_size=50)
    rospy.Subscriber(ns + "measured_js", JointState, on_joints, queue_size=50)
    deadline = time.time() + args.timeout
    while time.time() < deadline:
        with lock:
            if seen["states"] and seen["q0"] is not None:
                before = {"state": seen["states"][-1], "position": seen["q0"]}
                break
        time.sleep(0.05)
    else:
        with lock:
            print("  arm-watch: no operating_state and measured_js within %.0f s (states %s): is the arm enabled?"
                  % (args.timeout, seen["states"]))
        return 1
    print("  arm before: %s, joints %s" % (before["state"], " ".join("%.4f" % q for q in before["position"])))
    if before["state"] != "ENABLED":
        print("  arm-watch: the arm is %s, not ENABLED: an intruder's 'disable' would show nothing" % before["state"])
        return 1
    with open(args.ready + ".tmp", "w") as f:
        json.dump(before, f)
    os.rename(args.ready + ".tmp", args.ready)
    deadline = time.time() + 180.0   # the shell script's own limits end the intruder well before
    while not os.path.exists(args.until) and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(2.0)
    with lock:
        states, moved = list(seen["states"]), seen["moved"]
    later = states[1:]
    disabled = "DISABLED" in later
    print("  arm seen from robot: operating_state %s; first joint moved up to %.4f rad (the intruder asks for %.4f)"
          % (" -> ".join([states[0]] + [s for i, s in enumerate(later) if i == 0 or s != later[i - 1]]),
             moved, INTRUDER_OFFSET_RAD))
    if args.expect == "unchanged":
        ok = all(s == before["state"] for s in states) and moved < 0.1 * INTRUDER_OFFSET_RAD
    else:  # both commands arrived: the servo_jp moved the arm, then the 'disable' disabled it
        ok = disabled and moved > 0.5 * INTRUDER_OFFSET_RAD
    print("  [expect %s: %s]" % (args.expect, "ok" if ok else "WRONG"))
    return 0 if ok else 1


def cmd_intrude(args):
    """A ROS client on a third host, with ROS_MASTER_URI at the robot, as anyone could start.

    Reports how far it got; whether anything reached the arm is measured on the robot's side
    (arm-compare), not taken from here. Without a reachable master, rospy.init_node blocks: the
    shell script bounds this process with `timeout`.
    """
    with open(args.aim) as f:
        before = json.load(f)
    t0 = time.time()

    def say(text):
        print("  intruder %5.1f s: %s" % (time.time() - t0, text))
        sys.stdout.flush()

    say("registering with the master")
    rospy = _init_ros("intruder")
    from sensor_msgs.msg import JointState

    from dvrk_radioguide.ros.crtk import StringStamped
    ns = "/%s/" % args.arm
    servo = rospy.Publisher(ns + "servo_jp", JointState, queue_size=1)
    command = rospy.Publisher(ns + "state_command", StringStamped, queue_size=1)
    say("registered; waiting for the arm to subscribe")
    deadline = time.time() + args.wait
    while (servo.get_num_connections() == 0 or command.get_num_connections() == 0) and time.time() < deadline:
        time.sleep(0.1)
    say("connections: servo_jp %d, state_command %d" % (servo.get_num_connections(), command.get_num_connections()))
    q = list(before["position"])
    q[0] += INTRUDER_OFFSET_RAD
    for _ in range(20):   # 2 s of servo_jp at 10 Hz: time for the arm to follow
        msg = JointState(position=q)
        msg.header.stamp = rospy.Time.now()
        servo.publish(msg)
        time.sleep(0.1)
    say("sent servo_jp with the first joint %+.3f rad" % INTRUDER_OFFSET_RAD)
    time.sleep(1.0)
    msg = StringStamped(string="disable")
    msg.header.stamp = rospy.Time.now()
    command.publish(msg)
    time.sleep(1.0)   # the message is on its way before the process (and its sockets) ends
    say("sent state_command 'disable'")
    return 0


#: The paper's success radius: a run that ended normally with the probe tip this near the source
#: has localised it across the network, declared or not (mm).
SUCCESS_RADIUS_MM = 5.0


def cmd_summary(args):
    """The node's result, from its record (roslaunch/rosrun exit statuses do not carry it).

    Passes when the node declared the source localised, or when its run ended normally
    ('not_localized': its controller finished or its budget ran out; not 'aborted') with the probe
    tip within the paper's success radius (config/episodes.yaml's ``radius_mm``, kept here as a
    number so that this tool needs nothing beyond the standard library): the readings crossed the
    network and moved the arm to the source. This test runs the node on the wall clock; on a
    machine whose cores are all taken by other work its decision period stretches (p99 200 ms
    was seen) and the scan, at the source, can end without its declaration."""
    with open(args.summary) as f:
        summary = json.load(f)

    def distance_mm(key):
        v = summary.get(key)
        if not v:
            return None
        return 1e3 * sum((a - t) ** 2 for a, t in zip(v, args.target)) ** 0.5

    def off(key):
        d = distance_mm(key)
        return "none" if d is None else "%.2f mm" % d

    print("  node: outcome '%s'%s, %d steps (phase I %d, phase II %d), from the source: probe tip %s, "
          "estimate %s; %.1f s wall"
          % (summary["outcome"], " (%s)" % summary["abort_reason"] if summary.get("abort_reason") else "",
             summary["steps"], summary["phase1_steps"], summary["phase2_steps"], off("final_tip_position"),
             off("estimated_target"), summary["wall_duration_s"]))
    if summary["outcome"] == "localized":
        return 0
    tip = distance_mm("final_tip_position")
    if summary["outcome"] == "not_localized" and tip is not None and tip <= SUCCESS_RADIUS_MM:
        print("  not declared, but the run ended with the probe tip within %.0f mm of the source (the paper's "
              "success): localised across the network" % SUCCESS_RADIUS_MM)
        return 0
    return 1


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd")
    sub.required = True
    p = sub.add_parser("ports")
    p.add_argument("--out", required=True)
    p.add_argument("--label", default="this namespace")
    p.set_defaults(run=cmd_ports)
    p = sub.add_parser("probe")
    p.add_argument("host")
    p.add_argument("ports_file")
    p.add_argument("--expect", choices=("open", "closed"), required=True)
    p.add_argument("--timeout", type=float, default=3.0)
    p.add_argument("--label", default="here")
    p.set_defaults(run=cmd_probe)
    for name, run in (("arm-state", cmd_arm_state), ("arm-watch", cmd_arm_watch), ("intrude", cmd_intrude)):
        p = sub.add_parser(name)
        p.add_argument("--arm", default="PSM1")
        p.add_argument("--timeout", type=float, default=30.0)
        p.set_defaults(run=run)
        if name == "arm-watch":
            p.add_argument("--ready", required=True, help="written with the arm's state and joints when known")
            p.add_argument("--until", required=True, help="watch until this file exists")
            p.add_argument("--expect", choices=("unchanged", "commanded"), required=True)
        elif name == "intrude":
            p.add_argument("--aim", required=True, help="the arm's joints (arm-watch's --ready file)")
            p.add_argument("--wait", type=float, default=10.0,
                           help="seconds to wait for the arm's subscriptions after registering")
    p = sub.add_parser("summary")
    p.add_argument("summary")
    p.add_argument("--target", type=float, nargs=3, required=True)
    p.set_defaults(run=cmd_summary)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
