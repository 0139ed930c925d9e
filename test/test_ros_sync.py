"""The stamp synchroniser and the latest-frame-wins queue (pure Python, no rclpy)."""
from __future__ import annotations

import threading

from objcd_ros.ros.sync import LatestQueue, StampSynchronizer, Stream

MS = 1_000_000


def _sync(tol=0, timeout=500 * MS, **streams):
    return StampSynchronizer({k: v for k, v in streams.items()}, tol, timeout)


def test_exact_pairing_in_any_order():
    s = _sync(info=Stream(wait_if_unseen=True), pose=Stream(wait_if_unseen=True))
    assert s.add_master(100, "img100", 0) == []
    assert s.add("pose", 100, "pose100", 1) == []
    assert s.add("info", 99, "info99", 2) == []  # exact: 99 is not 100
    (e,) = s.add("info", 100, "info100", 3)
    assert (e.master, e.companions, e.missing, e.complete) == ("img100", {"info": "info100", "pose": "pose100"},
                                                               [], True)
    assert s.pending() == 0


def test_nearest_within_tolerance():
    s = _sync(tol=10, pose=Stream(wait_if_unseen=True))
    s.add("pose", 95, "p95", 0)
    s.add("pose", 103, "p103", 0)
    s.add("pose", 130, "p130", 0)
    (e,) = s.add_master(100, "img", 0)
    assert e.companions == {"pose": "p103"}
    assert s.add_master(150, "img150", 0) == []  # 130 is 20 away


def test_optional_streams_are_waited_for_only_once_seen():
    s = _sync(pose=Stream())
    (e,) = s.add_master(1, "a", 0)  # no pose ever seen: not held back
    assert e.complete and e.companions == {} and e.missing == []
    s.add("pose", 5, "p5", 0)
    assert s.add_master(10, "b", 0) == []  # pose seen: wait for the one of stamp 10
    assert s.poll(100 * MS) == []
    (e,) = s.poll(600 * MS)  # timed out: emitted without the pose, still complete
    assert e.master == "b" and e.missing == ["pose"] and e.complete


def test_required_stream_missing_after_timeout():
    s = _sync(dets=Stream(required=True))
    assert s.add_master(7, "img", 0) == []
    (e,) = s.poll(501 * MS)
    assert not e.complete and e.missing_required == ["dets"]


def test_pending_is_bounded():
    s = StampSynchronizer({"dets": Stream(required=True)}, 0, 10**12, max_pending=2)
    out = []
    for t in range(5):
        out += s.add_master(t, f"img{t}", 0)
    assert [e.master for e in out] == ["img0", "img1", "img2"] and s.overflow == 3 and s.pending() == 2
    assert all(not e.complete for e in out)


def test_latest_queue_drops_oldest_and_serves_priority_first():
    q = LatestQueue(2)
    assert q.put(1) == [] and q.put(2) == []
    assert q.put(3) == [1] and q.dropped == 1
    q.put_priority("kf")
    assert [q.get(0), q.get(0), q.get(0), q.get(0.01)] == ["kf", 2, 3, None]
    got = []
    t = threading.Thread(target=lambda: got.append(q.get(5)))
    t.start()
    q.put(9)
    t.join(5)
    assert got == [9]
    q.close()
    assert q.get(5) is None



def test_keyframe_queue_is_bounded_and_shares_the_worker_with_live_frames():
    q = LatestQueue(4, priority_max=3)
    dropped = [d for k in range(5) for d in q.put_priority(f"kf{k}")]
    assert dropped == ["kf0", "kf1"] and q.priority_dropped == 2 and q.priority_len() == 3
    q.put("live0")
    q.put("live1")
    # both waiting: they alternate, so the keyframe flood does not stop live output
    assert [q.get(0) for _ in range(6)] == ["kf2", "live0", "kf3", "live1", "kf4", None]


def test_first_frames_wait_for_a_grace_stream_then_name_it_unseen():
    s = StampSynchronizer({"pose": Stream(grace=True)}, 0, 500 * MS, grace_ns=2000 * MS)
    assert s.add_master(1, "a", 0) == []  # the first frame waits for its first pose
    (e,) = s.add("pose", 1, "p1", 100 * MS)
    assert e.companions == {"pose": "p1"} and e.missing == [] and e.unseen == []
    s2 = StampSynchronizer({"pose": Stream(grace=True)}, 0, 500 * MS, grace_ns=2000 * MS)
    assert s2.add_master(1, "a", 0) == []
    (e,) = s2.poll(600 * MS)  # within the grace: waited, then counted missing
    assert e.missing == ["pose"]
    (e,) = s2.add_master(2, "b", 2500 * MS)  # after the grace, a never-seen pose is not waited for
    assert e.missing == [] and e.unseen == ["pose"] and e.complete
