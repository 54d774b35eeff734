"""crtk_msgs as a real dVRK 2.2 speaks them.

The user's crtk_msgs is used where the workspace has one; `make` otherwise builds the stand-in
in msg_fallback/ (same definitions, same md5sums). A connection to a real dVRK is refused when
the md5sums differ, so they are checked on import rather than discovered at run time.
"""
EXPECTED_MD5 = {
    "crtk_msgs/OperatingState": "b1bd4021639d9d9c5fbfff78d6ff3158",
    "crtk_msgs/StringStamped": "5e3e46086181199270f1ac3a28a5977f",
}

try:
    from crtk_msgs.msg import OperatingState, StringStamped
except ImportError as exc:  # pragma: no cover - depends on the workspace
    raise ImportError(
        "crtk_msgs is not importable (%s): source the workspace's devel/setup.bash "
        "(make setup builds one) or install crtk_msgs in your catkin workspace" % exc
    )


def check_md5sums():
    """Raise RuntimeError naming the message whose md5sum differs from dVRK 2.2's."""
    for cls in (OperatingState, StringStamped):
        expected = EXPECTED_MD5[cls._type]
        if cls._md5sum != expected:
            raise RuntimeError(
                "%s has md5sum %s but a dVRK 2.2 expects %s: use crtk_msgs 1.1.0"
                % (cls._type, cls._md5sum, expected)
            )


check_md5sums()
