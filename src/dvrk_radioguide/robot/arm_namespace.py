"""The namespace of one dVRK arm: its name and the topics a client commands it on.

A dVRK console publishes each arm under ``/<arm>/`` (``/PSM1/measured_js``...; no ``dvrk/``
prefix since 2.0). A client that commands an arm must never reach another arm's namespace, so
the name is checked (``check_arm_name``: one plain ROS name component, no ``/``) and every
command topic is built here (``arm_topic``), from a fixed list (``ARM_COMMAND_TOPICS``).
"""
import re

#: ``~arm``: the dVRK's PSM names, or any ROS name of one plain component (a renamed console arm).
ARM_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
KNOWN_ARMS = ("PSM1", "PSM2", "PSM3")
#: The topics a client of the arm publishes on, relative to ``/<arm>/``.
ARM_COMMAND_TOPICS = ("state_command", "servo_jp", "move_jp", "hold")


class ArmNameError(ValueError):
    """An arm name or arm topic that would leave the arm's own namespace."""


def check_arm_name(name):
    """The arm name without slashes, or ArmNameError naming the fix (PSM1/PSM2/PSM3...)."""
    text = str(name).strip()
    stripped = text.strip("/")
    if not ARM_NAME_RE.match(stripped):
        raise ArmNameError("~arm %r is not an arm name. Fix: use PSM1, PSM2 or PSM3 (or the name of your "
                           "console's arm: a letter, then letters, digits or _; no '/')" % (name,))
    return stripped


def arm_topic(arm, name):
    """``/<arm>/<name>``: the absolute name of one of the arm's topics (never resolved elsewhere)."""
    arm = check_arm_name(arm)
    if name not in ARM_COMMAND_TOPICS and not re.match(r"^[a-z][a-z_/]*[a-z_]$", name):
        raise ArmNameError("not an arm topic name: %r" % (name,))
    topic = "/%s/%s" % (arm, name)
    if not topic.startswith("/%s/" % arm) or ".." in topic or "//" in topic:
        raise ArmNameError("topic %s is not under /%s/" % (topic, arm))
    return topic
