"""The crtk_msgs classes in use match the md5sums a real dVRK 2.2 expects."""
import os

import pytest

if os.environ.get("DVRK_RADIOGUIDE_REQUIRE_ROS"):  # set by make test: no skipping there
    from dvrk_radioguide.ros import crtk
else:
    crtk = pytest.importorskip("dvrk_radioguide.ros.crtk", reason="needs the catkin workspace (make test)")


def test_operating_state_md5_matches_dvrk():
    assert crtk.OperatingState._md5sum == "b1bd4021639d9d9c5fbfff78d6ff3158"
    assert crtk.OperatingState.__slots__ == ["header", "state", "is_homed", "is_busy"]


def test_string_stamped_md5_matches_dvrk():
    assert crtk.StringStamped._md5sum == "5e3e46086181199270f1ac3a28a5977f"
    assert crtk.StringStamped.__slots__ == ["header", "string"]


def test_check_md5sums_refuses_a_different_definition(monkeypatch):
    monkeypatch.setattr(crtk.OperatingState, "_md5sum", "0" * 32)
    with pytest.raises(RuntimeError, match="crtk_msgs/OperatingState"):
        crtk.check_md5sums()
