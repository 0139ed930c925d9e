"""objcd map eval: the per-object scorer on a hand-built case with every number worked out by hand.

Street: 8 objects at x = 0, 10, ..., 70 m; object k's box is [100k, 50, 100k + 40, 90] in every image.
Keyframes 100 / 200 / 300, drive frames 1000 / 1100 (drive "drive").

  id status       keyframe boxes    drive boxes   visible place    in scope / decidable
  1  UNCHANGED    100 200 300       1000 1100                       yes / -
  2  CHANGED      100 200           1000          (too small 1100)  yes / yes
  3  DISAPPEARED  100 200 300       -             drive 1000, 1100  yes / yes
  4  APPEARED     -                 1000 1100     keyframe 100      yes / yes
  5  UNCHANGED    100 200 300       1000 1100                       yes / -
  6  DISAPPEARED  100               -             (never in drive)  yes / no
  7  UNCHANGED    never visible                                     no
  8  CHANGED      never visible                                     no
  9  CHANGED      below the threshold in keyframe 100 (ignored)     no

Landmarks (votes = observations whose box hits the object's box with IoU >= 0.5):
  A UNCHANGED (0.3, 0, 0.4)   obj 1: 4 votes                    error 0.5
  B CHANGED   (10, 1, 0)      obj 2: 3 votes                    error 1.0
  C APPEARED  (12, 0, 0)      obj 2: 1 vote (+1 on no box)      duplicate -> false change
  D CHANGED   (20, 0, 3)      obj 3: 3 votes                    wrong status, error 3.0
  E APPEARED  tentative       obj 4: 2 votes                    right status, no position
  F UNOBSERVED (40.5, 0, 0)   obj 5: 1 vote                     duplicate (not a change)
  H UNCHANGED (40, 0, 0.2)    obj 5: 2 votes                    error 0.2
  I UNCHANGED (39, 0, 0)      obj 1: 1 vote, obj 5: 1 vote      tie -> nearer object 5; duplicate
  G CHANGED   (80, 0, 0)      no box (and one stamp in no image) unmatched -> false change
  J CHANGED   tentative       obj 9: 1 vote (ignored box)       right, but outside recall

Confirmed changes: B C D E G J = 6. Changed objects in scope: 2 3 4 6 = 4 (decidable 2 3 4).
Any change: found 2 3 4 9 -> P 4/6; in scope 2 3 4 -> R 3/4; F1 2 (2/3)(3/4) / (2/3 + 3/4) = 12/17;
decidable recall 3/3.
Exact status: found 2 (B CHANGED), 4 (E APPEARED), 9 (J CHANGED), not 3 (D says CHANGED)
-> P 3/6, R 2/4, F1 1/2.
Position errors: 1: 0.5, 2: 1.0, 3: 3.0, 5: 0.2 -> median 0.75, p90 1.0 + 0.7 * 2.0 = 2.4;
objects in >= 3 keyframes (1, 3, 5): 0.2 0.5 3.0 -> median 0.5, p90 0.5 + 0.8 * 2.5 = 2.5.
"""
import argparse
import json

import pytest

from objcd_ros.mapping.evaluate import add_eval_parser, evaluate_map


def box(k, dx=0):
    return [100 * k + dx, 50, 100 * k + 40 + dx, 90]


def obj(i, status, with_map=True, with_drive=True):
    g = {"position": [10.0 * (i - 1), 0.0, 0.0], "size": [1.0, 1.0, 2.0]}
    geo = {"map": g if with_map else None, "drive": g if with_drive else None}
    return {"id": i, "status": status, "category_map": "sign", "category_drive": "sign",
            "position": g["position"], "size": g["size"], "geometry": geo}


STATUS = {1: "UNCHANGED", 2: "CHANGED", 3: "DISAPPEARED", 4: "APPEARED", 5: "UNCHANGED", 6: "DISAPPEARED",
          7: "UNCHANGED", 8: "CHANGED", 9: "CHANGED"}


def keyframe(stamp, ids, visible, rest):
    return {"stamp_ns": stamp, "objects": [{"id": i, "category": "sign", "box": box(i), "status": STATUS[i]}
                                           for i in ids],
            "ignored": [], "visibility": {"visible": visible, "out_of_view": rest, "occluded": [], "too_small": []}}


def frame(stamp, ids, visible, small, rest):
    return {"stamp_ns": stamp, "drive": "drive", "keyframe_stamp_ns": 100,
            "objects": [{"id": i, "status": STATUS[i], "category_keyframe": "sign", "category_live": "sign",
                         "box_keyframe": None, "box_live": box(i), "matched": False} for i in ids],
            "ignored": [], "visibility": {"visible": visible, "out_of_view": rest, "occluded": [], "too_small": small}}


def ground_truth():
    objects = [obj(i, s, with_map=s != "APPEARED", with_drive=s != "DISAPPEARED") for i, s in STATUS.items()]
    keyframes = [keyframe(100, [1, 2, 3, 5, 6], [1, 2, 3, 4, 5, 6], [7, 8]),
                 keyframe(200, [1, 2, 3, 5], [1, 2, 3, 5], [4, 6, 7, 8, 9]),
                 keyframe(300, [1, 3, 5], [1, 3, 5], [2, 4, 6, 7, 8, 9])]
    keyframes[0]["ignored"] = [{"id": 9, "box": [20, 10, 22, 12]}]
    keyframes[0]["visibility"]["occluded"] = [9]
    frames = [frame(1000, [1, 2, 4, 5], [1, 2, 3, 4, 5], [], [6, 7, 8, 9]),
              frame(1100, [1, 4, 5], [1, 3, 4, 5], [2], [6, 7, 8, 9])]
    return {"objects": objects, "keyframes": keyframes, "frames": frames, "bad_frames": [],
            "drives": [{"name": "drive", "frames": frames, "bad_frames": []}]}


def lm(lid, status, position, obs):
    return {"id": lid, "category": "sign", "position": position, "status": status, "confidence": 0.9,
            "observations": [{"source": s, "stamp_ns": t, "box": b, "category": "sign"} for s, t, b in obs]}


def landmarks():
    return [
        lm("A", "UNCHANGED", [0.3, 0, 0.4], [("map", 100, box(1, 2)), ("map", 200, box(1)), ("map", 300, box(1)),
                                             ("drive", 1000, box(1, -2))]),
        lm("B", "CHANGED", [10, 1, 0], [("map", 100, box(2)), ("map", 200, box(2)), ("drive", 1000, box(2, 3))]),
        lm("C", "APPEARED", [12, 0, 0], [("drive", 1000, box(2, 1)), ("drive", 1100, box(2))]),
        lm("D", "CHANGED", [20, 0, 3], [("map", 100, box(3)), ("map", 200, box(3)), ("map", 300, box(3))]),
        lm("E", "APPEARED", None, [("drive", 1000, box(4)), ("drive", 1100, box(4, 2))]),
        lm("F", "UNOBSERVED", [40.5, 0, 0], [("map", 100, box(5))]),
        lm("H", "UNCHANGED", [40, 0, 0.2], [("map", 200, box(5)), ("map", 300, box(5))]),
        lm("I", "UNCHANGED", [39, 0, 0], [("map", 300, box(1, 4)), ("drive", 1100, box(5))]),
        lm("G", "CHANGED", [80, 0, 0], [("map", 100, box(7)), ("drive", 999, box(5))]),
        lm("J", "CHANGED", None, [("map", 100, [20, 10, 22, 12.5])]),
    ]


def test_hand_built_case():
    ev = evaluate_map(landmarks(), ground_truth())
    rows = {r["id"]: r for r in ev["rows"]}
    assert {k: r["object_id"] for k, r in rows.items()} == {"A": 1, "B": 2, "C": 2, "D": 3, "E": 4, "F": 5, "H": 5,
                                                             "I": 5, "G": None, "J": 9}
    assert [rows[k]["votes"] for k in "ABCDEFHIGJ"] == [4, 3, 1, 3, 2, 1, 2, 1, 0, 1]
    assert (ev["landmarks"], ev["tentative"], ev["matched_landmarks"], ev["unmatched_landmarks"]) == (10, 2, 9, 1)
    assert ev["unmatched_by_status"] == {"CHANGED": 1}
    assert ev["duplicate_landmarks"] == 3
    assert ev["duplicates_by_status"] == {"APPEARED": 1, "UNCHANGED": 1, "UNOBSERVED": 1}
    assert ev["observations_without_truth"] == 1
    assert (ev["objects_in_scope"], ev["changed_objects"], ev["decidable_changed_objects"]) == (6, 4, 3)
    assert ev["changed_by_status"] == {"CHANGED": 1, "DISAPPEARED": 2, "APPEARED": 1}
    assert ev["confirmed_changes"] == 6
    a, s = ev["any_change"], ev["exact_status"]
    assert (a["found"], a["recall"], a["decidable_recall"]) == (4, 0.75, 1.0)
    assert a["precision"] == pytest.approx(4 / 6) and a["f1"] == pytest.approx(12 / 17)
    assert (s["found"], s["precision"], s["recall"], s["f1"]) == (3, 0.5, 0.5, 0.5)
    assert ev["confusion"] == {"UNCHANGED": {"UNCHANGED": 2}, "CHANGED": {"CHANGED": 1}, "APPEARED": {"APPEARED": 1},
                               "DISAPPEARED": {"CHANGED": 1, "missing": 1}}
    pe = ev["position_error_m"]
    assert pe["all"]["n"] == 4 and pe["all"]["median"] == pytest.approx(0.75) and pe["all"]["p90"] == pytest.approx(2.4)
    m3 = pe["keyframes_ge_3"]
    assert m3["n"] == 3 and m3["median"] == pytest.approx(0.5) and m3["p90"] == pytest.approx(2.5)
    assert rows["A"]["position_error_m"] == pytest.approx(0.5) and rows["F"]["position_error_m"] is None


def test_one_landmark_per_object_is_perfect():
    """Only the first landmark of each object, every status right: precision and recall 1."""
    gt = ground_truth()
    good = [lm(str(i), STATUS[i], [10.0 * (i - 1), 0, 0], [("map" if STATUS[i] != "APPEARED" else "drive",
                                                              100 if STATUS[i] != "APPEARED" else 1000, box(i))])
            for i in (1, 2, 3, 4, 5, 6)]
    ev = evaluate_map(good, gt)
    assert ev["any_change"]["precision"] == ev["any_change"]["recall"] == ev["exact_status"]["f1"] == 1.0
    assert ev["position_error_m"]["all"]["median"] == 0.0 and ev["duplicate_landmarks"] == 0
    ev = evaluate_map(good[:1], gt)  # no change claimed: precision undefined, recall 0
    assert ev["any_change"]["precision"] is None and ev["any_change"]["recall"] == 0.0


def _parser():
    ap = argparse.ArgumentParser(prog="objcd")
    sub = ap.add_subparsers(dest="command")
    m = sub.add_parser("map")
    add_eval_parser(m.add_subparsers(dest="map_command"))
    return ap


def test_cli_with_jsonl_and_report(tmp_path, capsys):
    gt_path, lm_path, rep = tmp_path / "gt.json", tmp_path / "map.jsonl", tmp_path / "r.report.jsonl"
    gt_path.write_text(json.dumps(ground_truth()))
    lm_path.write_text("".join(json.dumps(r) + "\n" for r in landmarks()))
    rec = dict(category="sign", confirmed=True, change=True, observations=3, agreements=3, first_stamp_ns=1000,
               last_stamp_ns=1100)
    records = [{"record": "header", "k": 3, "n": 5},
               {"record": "new_object", "id": "n1", "status": "APPEARED", "keyframe_stamp_ns": 100,
                "keyframe_box": None, "frames": [{"stamp_ns": 1000, "status": "APPEARED", "live_box": box(4)}], **rec},
               {"record": "map_object", "id": "m1", "status": "CHANGED", "keyframe_stamp_ns": 100,
                "keyframe_box": box(1), "frames": [{"stamp_ns": 1000, "status": "CHANGED", "live_box": box(1)}], **rec}]
    rep.write_text("".join(json.dumps(r) + "\n" for r in records))
    args = _parser().parse_args(["map", "eval", str(lm_path), "--ground-truth", str(gt_path), "--report", str(rep),
                                 "--json", str(tmp_path / "ev.json")])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "map, any change" in out and "66.7 %" in out and "75.0 %" in out
    assert "report, any change" in out and "50.0 %" in out  # 1 of 2 records right, 1 of 2 changed objects found
    ev = json.loads((tmp_path / "ev.json").read_text())
    assert ev["report"]["precision"] == 0.5 and ev["report"]["recall"] == 0.5 and ev["any_change"]["found"] == 4


@pytest.mark.parametrize("line, words", [
    ("{not json", "not JSON"),
    (json.dumps({"id": 3, "status": "CHANGED", "observations": []}), "id: must be a string"),
    (json.dumps({"id": "a", "status": "GONE", "observations": []}), "status: must be one of"),
    (json.dumps({"id": "a", "status": "CHANGED", "position": [1, 2], "observations": []}), "position"),
    (json.dumps({"id": "a", "status": "CHANGED", "observations": [{"source": "map", "stamp_ns": 1,
                                                                   "box": [5, 5, 1, 1]}]}), "observations[0].box"),
])
def test_bad_landmark_files_say_where(tmp_path, line, words):
    p = tmp_path / "bad.jsonl"
    p.write_text(json.dumps(landmarks()[0]) + "\n" + line + "\n")
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps(ground_truth()))
    args = _parser().parse_args(["map", "eval", str(p), "--ground-truth", str(gt)])
    with pytest.raises(ValueError, match=f"bad.jsonl:2: .*{words[:12]}".replace("[", r"\[")):
        args.func(args)


def test_ground_truth_without_3d_objects_is_refused(tmp_path):
    gt = ground_truth()
    del gt["objects"]
    with pytest.raises(ValueError, match="no 'objects'"):
        evaluate_map(landmarks(), gt)


def test_real_map_store_and_its_export_score_the_same(tmp_path, capsys):
    """objcd map build + update on a small synth street (ground-truth boxes as detections, through the
    demo's scorecard), then objcd map eval on MAP.db and on its jsonl export: the same figures."""
    from objcd_ros.cli import main
    from objcd_ros.mapping.scorecard import score_street

    street, db, exp = tmp_path / "street", tmp_path / "street.db", tmp_path / "street.jsonl"
    assert main(["synth-bag", "--out", str(street), "--size", "256x128", "--live-frames", "8", "--detections",
                 "--seed", "4"]) == 0
    gt = str(street / "ground_truth.json")
    cache = tmp_path / "survey.db"
    card = score_street(street / "map", [street / "drive"], gt, db, external=True, survey_cache=cache)
    assert card.db == db and "objcd map build" not in card.text and card.seconds > 0 and not card.survey_cached
    assert "landmarks" in card.log.read_text()  # the commands' own output went to the log
    again = score_street(street / "map", [street / "drive"], gt, tmp_path / "again.db", external=True,
                         survey_cache=cache)  # the survey map from the cache, the same figures
    assert again.survey_cached and again.scores == card.scores
    assert not score_street(street / "map", [street / "drive"], gt, tmp_path / "other.db", external=True,
                            survey_cache=cache, settings=["min_views=3"]).survey_cached  # other settings
    assert main(["map", "export", str(db), "--format", "jsonl", "-o", str(exp)]) == 0
    capsys.readouterr()
    assert main(["map", "eval", str(db), "--ground-truth", gt, "--json", str(tmp_path / "a.json")]) == 0
    assert main(["map", "eval", str(exp), "--ground-truth", gt, "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert a == b == json.loads(json.dumps(card.scores)) and a["landmarks"] > 5 and a["drives"] == ["drive"]
    # ground-truth boxes as detections: every landmark's observations are ground-truth boxes
    assert a["unmatched_landmarks"] == 0 and a["observations_without_truth"] == 0
    assert "map, any change" in capsys.readouterr().out
    (tmp_path / "foreign.db").write_bytes(b"SQLite format 3\x00" + bytes(200))
    assert main(["map", "eval", str(tmp_path / "foreign.db"), "--ground-truth", gt]) == 1
    err = capsys.readouterr().err
    assert "foreign.db" in err and "Traceback" not in err
    with pytest.raises(ValueError, match="objcd map build failed"):
        score_street(street / "drive", [street / "drive"], gt, tmp_path / "x.db", external=True)
