"""One drive against a known map, with exact geometry (no model): association and evidence per frame,
candidate new objects, and the decisions after the drive is written."""
from __future__ import annotations

import math

import numpy as np

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping import update as U
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Landmark, Observation
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.observe import LiveFrame, Observer
from objcd_ros.mapping.store import MapStore
from objcd_ros.mapping.tracks import View

K = intrinsics(640, 360, 90.0)
SIZE = (360, 640)
SURVEY = {  # id -> (position, size (w, h), category)
    "kept": (np.array([25.0, 4.0, 1.0]), (0.8, 1.0), "trash_bin"),
    "gone": (np.array([30.0, -4.5, 2.0]), (0.6, 0.6), "traffic_sign"),
    "replaced": (np.array([35.0, 4.5, 1.0]), (0.8, 1.0), "trash_bin"),
    "sign": (np.array([40.0, -4.5, 2.0]), (0.6, 0.6), "traffic_sign"),
}
NEW = (np.array([32.0, 5.0, 0.5]), (1.5, 0.5), "bench")  # not in the survey
REPLACEMENT = "bollard"


def _box(X, wh, K, T):
    p, z = project(X[None], K, T)
    hw, hh = 0.5 * wh[0] * K[0, 0] / z[0], 0.5 * wh[1] * K[1, 1] / z[0]
    return np.array([p[0, 0] - hw, p[0, 1] - hh, p[0, 0] + hw, p[0, 1] + hh])


def _detected(b):
    """What a detector reports of a projected box: the part inside the image, if at least half of it is."""
    c = np.clip(b, [0, 0, 0, 0], [640, 360, 640, 360])
    area = lambda x: max(0.0, x[2] - x[0]) * max(0.0, x[3] - x[1])  # noqa: E731
    return c if area(c) >= 0.5 * area(b) else None


def _survey_store(db: str) -> dict:
    keys = [View(10**9 * k, K, camera_pose(3.0 * k, -1.0, 1.5, yaw=math.radians(math.sin(k))), SIZE, k)
            for k in range(8)]
    lms, ids = [], {}
    for name, (X, wh, cat) in SURVEY.items():
        lm = Landmark(cat, X, np.array(wh), 0.05, None, views=3)
        lm.observations = [Observation("map", v.stamp_ns, tuple(_box(X, wh, K, v.T)), cat) for v in keys[:3]]
        lms.append(lm)
    write_survey(db, "/survey", "fp", [(v, "cam") for v in keys], lms, {})
    with MapStore(db) as st:
        for lm, name in zip(st.landmarks(), SURVEY):
            ids[name] = lm.id
    return ids


def _drive(frames: int = 25):
    out = []
    for i in range(frames):
        T = camera_pose(8.0 + 0.6 * i, -1.3 + 0.3 * math.sin(i / 3), 1.45, yaw=math.radians(6 * math.sin(i / 4)))
        v = View(5 * 10**9 + i * 10**8, K, T, SIZE, i)
        boxes, cats = [], []
        for name, (X, wh, cat) in SURVEY.items():
            if name == "gone":
                continue
            b = _detected(_box(X, wh, K, T))
            if b is not None:
                boxes.append(b)
                cats.append(REPLACEMENT if name == "replaced" else cat)
        b = _detected(_box(NEW[0], NEW[1], K, T))
        if b is not None:
            boxes.append(b)
            cats.append(NEW[2])
        m = len(boxes)
        out.append(LiveFrame(v, np.array(boxes).reshape(-1, 4), cats, np.ones(m), None))
    return out


def test_one_drive_gives_unchanged_disappeared_changed_and_appeared(tmp_path):
    db = str(tmp_path / "MAP.db")
    ids = _survey_store(db)
    cfg = MapConfig()
    store = MapStore(db)
    obs = Observer(cfg, U.LandmarkCache(store), cfg.live_max_gap)
    stats = [obs.step(lf) for lf in _drive()]
    assert sum(s.associated for s in stats) > 0 and not any(s.far for s in stats)
    ev = obs.evidence
    assert ev[ids["kept"]].same > 5 and ev[ids["kept"]].missed == 0
    assert ev[ids["gone"]].missed > 5 and ev[ids["gone"]].same == 0
    assert ev[ids["replaced"]].changed > 3  # another category at the landmark's place
    summ = U.DriveSummary(bag="d")
    new = U._candidates(obs, store, cfg, summ)
    assert [lm.category for lm in new] == ["bench"] and lm_close(new[0].X, NEW[0])
    U.write_drive(store, "/d", "drive-fp", obs, new, cfg, summ, [1])
    status = {lm.id: lm.status for lm in store.landmarks()}
    assert status[ids["kept"]] == "UNCHANGED" and status[ids["sign"]] == "UNCHANGED"
    assert status[ids["gone"]] == "DISAPPEARED"
    assert status[ids["replaced"]] == "CHANGED"
    born = [lm for lm in store.landmarks() if lm.origin == "drive"]
    assert len(born) == 1 and born[0].status == "APPEARED" and born[0].survey_views >= 2
    events = store.con.execute("SELECT old_status, new_status FROM events WHERE drive_id = 2").fetchall()
    assert ("UNOBSERVED", "DISAPPEARED") in events and ("UNOBSERVED", "APPEARED") in events
    store.close()


def lm_close(X, Y, tol: float = 0.3) -> bool:
    return float(np.linalg.norm(np.asarray(X) - np.asarray(Y))) < tol
