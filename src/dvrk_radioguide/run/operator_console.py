"""The operator console of the localisation node, without ROS: prompts and the lines it prints.

``Prompter.confirm(question)`` asks before anything moves and returns True (go on) or False
(the operator said no). It raises ``OperatorAbort`` on Ctrl+C, Ctrl+D (end of input) or when
``is_shutdown()`` turns true while waiting. rospy's SIGINT handler swallows the
KeyboardInterrupt, so a plain ``input()`` would go on blocking after Ctrl+C until Enter: the
console is read with ``read_line`` instead, which polls stdin with ``select`` and checks
``is_shutdown()`` between polls. With ``auto_confirm`` every question is answered yes and
printed as such.

Without a console (stdin closed or not a terminal, as under roslaunch) and without
``auto_confirm``, a prompt never reads stdin: it waits for an answer from ``remote()`` (the
node's ``~confirm`` topic) or for shutdown, so the arm never moves on its own.
"""
import math
import os
import select
import sys
import time

from ..robot import psm_model

YES = ("y", "yes")
NO = ("n", "no")


class OperatorAbort(Exception):
    """The operator or the system ended the run at a prompt (the message says how)."""


def parse_answer(text):
    """True for y/yes, False for n/no (any case, surrounding spaces ignored), None otherwise."""
    word = str(text).strip().lower()
    if word in YES:
        return True
    if word in NO:
        return False
    return None


def stdin_is_console(stream=None):
    """Whether prompts can be answered on ``stream`` (default sys.stdin): open and a terminal."""
    stream = sys.stdin if stream is None else stream
    try:
        return stream is not None and not stream.closed and stream.isatty()
    except (AttributeError, ValueError):
        return False


def read_line(prompt, is_shutdown=lambda: False, fd=None, out=None, poll_s=0.1):
    """One line from the console (without its newline), interruptible.

    Writes ``prompt`` to ``out`` (default sys.stdout), then polls ``fd`` (default stdin's) with
    ``select`` every ``poll_s``: raises ``KeyboardInterrupt`` once ``is_shutdown()`` is true (a
    Ctrl+C that rospy swallowed) and ``EOFError`` at end of input (Ctrl+D). Reads the file
    descriptor unbuffered, so nothing typed is held back in a buffer that ``select`` cannot see;
    whatever came after the first line in the same read is dropped: no answer is taken ahead of
    the question it would answer.
    """
    fd = sys.stdin.fileno() if fd is None else fd
    out = sys.stdout if out is None else out
    out.write(prompt)
    out.flush()
    data = b""
    while True:
        if is_shutdown():
            raise KeyboardInterrupt
        ready, _, _ = select.select([fd], [], [], poll_s)
        if not ready:
            continue
        chunk = os.read(fd, 1024)
        if not chunk:
            if data:
                return data.decode(errors="replace").rstrip("\r\n")
            raise EOFError
        data += chunk
        if b"\n" in data:
            return data.split(b"\n", 1)[0].decode(errors="replace").rstrip("\r")


class Prompter(object):
    """Yes/no prompts for the node. ``input_fn`` reads a line (raises EOFError at end of input),
    ``print_fn`` prints, ``is_shutdown`` tells when to stop waiting, ``console`` whether stdin
    can be used, ``remote()`` returns a pending remote answer (True/False) or None, and
    ``sleep`` waits between polls when there is no console."""

    def __init__(self, auto_confirm=False, input_fn=None, print_fn=print, is_shutdown=lambda: False,
                 console=None, remote=lambda: None, sleep=time.sleep, waiting_note=None):
        self.auto_confirm = bool(auto_confirm)
        self.input_fn = (lambda prompt: read_line(prompt, self.is_shutdown)) if input_fn is None else input_fn
        self.print_fn = print_fn
        self.is_shutdown = is_shutdown
        self.console = stdin_is_console() if console is None else bool(console)
        self.remote = remote
        self.sleep = sleep
        self.waiting_note = waiting_note or "no console on stdin: answer with the ~confirm topic or stop with Ctrl+C"
        self.asked = []

    def confirm(self, question):
        """Ask ``question`` (it should say what will move); True to go on, False for no."""
        self.asked.append(question)
        if self.is_shutdown():
            raise OperatorAbort("shutdown requested before the prompt: %s" % question)
        if self.auto_confirm:
            self.print_fn("[operator] %s [y/n] y (auto_confirm)" % question)
            return True
        if not self.console:
            return self._wait_remote(question)
        while True:
            try:
                answer = self.input_fn("[operator] %s [y/n] " % question)
            except EOFError:
                raise OperatorAbort("end of input (Ctrl+D) at the prompt: %s" % question)
            except KeyboardInterrupt:
                raise OperatorAbort("Ctrl+C at the prompt: %s" % question)
            if self.is_shutdown():
                raise OperatorAbort("shutdown (Ctrl+C) at the prompt: %s" % question)
            value = parse_answer(answer)
            if value is not None:
                return value
            self.print_fn("[operator] please answer y or n")

    def _wait_remote(self, question):
        self.print_fn("[operator] %s [y/n]  (waiting: %s)" % (question, self.waiting_note))
        while True:
            if self.is_shutdown():
                raise OperatorAbort("shutdown while waiting for confirmation: %s" % question)
            value = self.remote()
            if value is not None:
                self.print_fn("[operator] answer from ~confirm: %s" % ("yes" if value else "no"))
                return bool(value)
            try:
                self.sleep(0.05)
            except KeyboardInterrupt:
                raise OperatorAbort("Ctrl+C while waiting for confirmation: %s" % question)


def _num(value, spec):
    try:
        value = float(value)
    except (TypeError, ValueError):
        return "-"
    return "-" if value != value or value in (float("inf"), float("-inf")) else spec % value


def format_step_line(phase, step, of, cps_raw, cps_filtered, angle_deg=None, distance_mm=None):
    """One console line per control step: phase, step k of n, CPS raw and filtered, estimate."""
    return "[%-17s] step %4d/%-4d  CPS raw %8s  filtered %8s  est. angle %6s deg  distance %7s mm" % (
        phase, step, of, _num(cps_raw, "%.2f"), _num(cps_filtered, "%.2f"), _num(angle_deg, "%.1f"),
        _num(distance_mm, "%.1f"))


def format_arm_state(arm, state):
    """'PSM1: ENABLED, homed, idle' from (state, is_homed, is_busy) or None."""
    if state is None:
        return "%s: no operating_state yet" % arm
    name, homed, busy = state
    return "%s: %s, %s, %s" % (arm, name, "homed" if homed else "not homed", "busy" if busy else "idle")


def _mm(value_m):
    # round first, then + 0.0, so that a tiny negative number prints as 0.0, not -0.0
    return "%.1f" % (round(1e3 * float(value_m), 1) + 0.0)


def format_vector_mm(v):
    """A position (m) as '(x, y, z) mm', one decimal."""
    return "-" if v is None else "(%s) mm" % ", ".join(_mm(x) for x in v)


#: How the console names the joints (dVRK order).
JOINT_LABELS = ("yaw", "pitch", "insertion", "roll", "wrist pitch", "wrist yaw")


def format_joints(q):
    """Joint values with their units: 'yaw 0.0 deg, pitch 0.0 deg, insertion 80.0 mm, ...'."""
    parts = []
    for label, kind, value in zip(JOINT_LABELS, psm_model.JOINT_TYPES, q):
        if kind == psm_model.PRISMATIC:
            parts.append("%s %s mm" % (label, _mm(value)))
        else:
            parts.append("%s %.1f deg" % (label, round(math.degrees(float(value)), 1) + 0.0))
    return ", ".join(parts)


def format_summary(summary, record_dir=None):
    """The end-of-run summary printed on the console (from a summary dict of run_record)."""
    lines = [
        "==== localisation summary ====",
        "mode %s: %s%s" % (summary["mode"], summary["outcome"].upper(),
                           "" if not summary.get("abort_reason") else " (%s)" % summary["abort_reason"]),
        "steps: phase I %d, phase II %d, total %d" % (summary["phase1_steps"], summary["phase2_steps"],
                                                      summary["steps"]),
        "final probe tip:    %s in %s" % (format_vector_mm(summary.get("final_tip_position")), summary["frame_id"]),
        "estimated source:   %s%s" % (format_vector_mm(summary.get("estimated_target")),
                                      "" if summary.get("estimate_sigma_mm") is None
                                      else " (sigma %.1f mm)" % summary["estimate_sigma_mm"]),
        "duration: %.1f s ROS time%s, %.1f s wall" % (summary["duration_s"],
                                                     " (simulated)" if summary["use_sim_time"] else "",
                                                     summary["wall_duration_s"]),
    ]
    period = summary.get("cycle_period")
    if period:
        lines.append("decision period: %.1f +- %.1f ms (p99 %.1f, max %.1f) over %d cycles"
                     % (period["mean"], period["std"], period["p99"], period["max"], period["n"]))
    if record_dir:
        lines.append("record: %s" % record_dir)
    return "\n".join(lines)
