"""At exit the localisation node waits until its queued messages have left
(``localize_node.wait_queues_sent``): its last status names the record's folder, and a fixed
pause was too short for it on a loaded machine."""
import os
import threading
import time
from types import SimpleNamespace

import pytest

if os.environ.get("DVRK_RADIOGUIDE_REQUIRE_ROS"):  # set by make test: no skipping there
    from dvrk_radioguide.ros import localize_node
else:
    localize_node = pytest.importorskip("dvrk_radioguide.ros.localize_node",
                                        reason="needs the catkin workspace (make test)")


class _Manager(object):
    """A topic manager with one publisher whose one connection holds ``queue``."""

    def __init__(self, queue):
        self.pubs = {"/hl/status": SimpleNamespace(connections=[SimpleNamespace(_queue=queue)]),
                     "/hl/cps_raw": SimpleNamespace(connections=[SimpleNamespace()])}  # no queue: none held


def test_exit_waits_until_the_queues_are_sent(monkeypatch):
    queue = ["status 1", "status 2 (the record)"]
    monkeypatch.setattr(localize_node.rospy.topics, "get_topic_manager", lambda: _Manager(queue))
    assert localize_node.queued_messages() == 2

    def sender():  # the queue thread, slow on a loaded machine
        time.sleep(0.3)
        del queue[:]

    thread = threading.Thread(target=sender)
    start = time.time()
    thread.start()
    assert localize_node.wait_queues_sent(30.0)
    assert time.time() - start >= 0.3 and not queue
    thread.join()


def test_exit_gives_up_on_a_queue_that_never_empties(monkeypatch):
    monkeypatch.setattr(localize_node.rospy.topics, "get_topic_manager", lambda: _Manager(["stuck"]))
    start = time.time()
    assert not localize_node.wait_queues_sent(0.2)
    assert time.time() - start >= 0.2
