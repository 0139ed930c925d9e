"""Change report: temporal voting, new-object tracking, JSON Lines round trip, ground-truth scoring, sheets."""
import json

import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.report.changes import (ChangeEntry, FrameChanges, ReportBuilder, build_report, evaluate,
                                     read_report, vote, write_report)

CFG = dict(width=160, height=96, live_frames=12, keyframe_spacing=3.0, speed=6.0, seed=5)


def test_vote_k_of_last_n():
    assert vote(["CHANGED"] * 3, 3, 5) == ("CHANGED", 3)
    assert vote(["CHANGED", "UNCHANGED", "CHANGED"], 3, 5) == (None, 2)
    # only the last n count: an old run of CHANGED is outvoted by newer UNCHANGED
    assert vote(["CHANGED"] * 4 + ["UNCHANGED"] * 5, 3, 5) == ("UNCHANGED", 5)
    # OUT_OF_VIEW and UNKNOWN never vote, and do not push votes out of the window
    assert vote(["DISAPPEARED", "OUT_OF_VIEW", "DISAPPEARED", "UNKNOWN", "OUT_OF_VIEW", "DISAPPEARED"], 3, 3) \
        == ("DISAPPEARED", 3)
    assert vote(["OUT_OF_VIEW"] * 9, 1, 1) == (None, 0)
    # k <= n / 2: a tie confirms neither status, whichever arrived first
    assert vote(["CHANGED", "CHANGED", "UNCHANGED", "UNCHANGED"], 2, 4) == (None, 2)
    assert vote(["UNCHANGED", "UNCHANGED", "CHANGED", "CHANGED"], 2, 4) == (None, 2)
    assert vote(["CHANGED", "UNCHANGED", "UNCHANGED", "CHANGED", "DISAPPEARED"], 2, 5) == (None, 2)
    assert vote(["CHANGED", "UNCHANGED", "UNCHANGED", "DISAPPEARED"], 2, 4) == ("UNCHANGED", 2)
    with pytest.raises(ValueError):
        ReportBuilder(k=4, n=3)


def _frame(i, changes):
    return FrameChanges(stamp_ns=1000 + i, frame_id="cam", keyframe_stamp_ns=7, map_keyframe_id="kf7",
                        changes=changes)


def test_one_bad_frame_is_no_change_and_out_of_view_is_not_disappeared():
    frames = []
    for i in range(6):
        a = ChangeEntry("CHANGED" if i == 2 else "UNCHANGED", 0, 0, [10, 10, 20, 30], [12, 10, 22, 30],
                        "bench", "bench", map_object_id="kf7/0")
        b = ChangeEntry("OUT_OF_VIEW" if i < 5 else "DISAPPEARED", -1, 1, None, [50, 5, 60, 20], "", "sign",
                        map_object_id="kf7/1")
        frames.append(_frame(i, [a, b]))
    recs = {r["id"]: r for r in build_report(frames, k=2, n=3)}
    a, b = recs["kf7/0"], recs["kf7/1"]
    assert a["status"] == "UNCHANGED" and a["confirmed"] and not a["change"]
    assert a["observations"] == 6 and a["votes"] == {"CHANGED": 1, "UNCHANGED": 5} and a["agreements"] == 3
    assert a["keyframe_box"] == [12, 10, 22, 30] and a["category"] == "bench"
    assert [f["stamp_ns"] for f in a["frames"]] == list(range(1000, 1006))
    assert b["out_of_view"] == 5 and b["observations"] == 1 and b["status"] == "UNCONFIRMED" and not b["change"]


def test_new_objects_are_tracked_across_frames():
    frames = []
    for i in range(5):
        moving = ChangeEntry("APPEARED", 0, -1, [40 + 3 * i, 20, 60 + 3 * i, 60], None, "cone", "")
        flash = [ChangeEntry("APPEARED", 1, -1, [100, 10, 110, 20], None, "sign", "")] if i == 3 else []
        frames.append(_frame(i, [moving, *flash]))
    recs = build_report(frames, k=3, n=5)
    new = [r for r in recs if r["record"] == "new_object"]
    assert len(new) == 2
    track = max(new, key=lambda r: r["observations"])
    assert track["observations"] == 5 and track["status"] == "APPEARED" and track["change"]
    assert track["first_stamp_ns"] == 1000 and track["last_stamp_ns"] == 1004
    flash = min(new, key=lambda r: r["observations"])
    assert flash["observations"] == 1 and not flash["confirmed"]  # a one-frame false alarm is not a change


def _oracle_frames(gt, flip_every=0):
    """FrameChanges as a perfect detector would give them (the sidecar's own statuses and boxes)."""
    keys = {k["stamp_ns"]: k for k in gt["keyframes"]}
    out = []
    for j, f in enumerate(gt["frames"]):
        kobjs = {o["id"]: i for i, o in enumerate(keys[f["keyframe_stamp_ns"]]["objects"])}
        ch = []
        for o in f["objects"]:
            st = o["status"]
            if st == "UNCHANGED" and not (o["box_keyframe"] and o["box_live"]):
                if not o["box_keyframe"]:
                    continue  # in the live view only (outside the keyframe's): a perfect system says nothing
                st = "OUT_OF_VIEW"
            if flip_every and j % flip_every == flip_every - 1 and st == "UNCHANGED":
                st = "CHANGED"  # a bad frame: every unchanged object looks changed
            ki = kobjs.get(o["id"], -1) if o["box_keyframe"] else -1
            ch.append(ChangeEntry(st, -1, ki, o["box_live"], o["box_keyframe"], o["category_live"] or "",
                                  o["category_keyframe"] or "",
                                  map_object_id=f"{f['keyframe_stamp_ns']}/{ki}" if ki >= 0 else ""))
        out.append(FrameChanges(f["stamp_ns"], "camera_optical_frame", f["keyframe_stamp_ns"],
                                str(f["keyframe_stamp_ns"]), ch))
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

    out = tmp_path_factory.mktemp("rep") / "demo"
    info = write_demo_bags(out, BagConfig(**CFG))
    return out, info, json.loads(open(info["sidecar"]).read())


def test_oracle_scores_perfect_precision_and_voting_rejects_bad_frames(bags, tmp_path):
    _, _, gt = bags
    good = build_report(_oracle_frames(gt), k=2, n=3)
    ev = evaluate(good, gt)
    assert ev["true_changes"] > 0 and ev["predicted_changes"] > 0
    assert ev["precision"] == 1.0 and ev["status_precision"] == 1.0
    assert ev["recall"] >= 0.3  # objects seen in fewer than k frames cannot be confirmed
    # one bad frame in four (the last one too): with 2-of-3 voting no unchanged object becomes a confirmed change
    noisy = evaluate(build_report(_oracle_frames(gt, flip_every=4), k=2, n=3), gt)
    assert noisy["precision"] == 1.0
    # without voting (k = n = 1) the same bad frames do produce false changes: the test can fail
    assert evaluate(build_report(_oracle_frames(gt, flip_every=4), k=1, n=1), gt)["precision"] < 1.0
    # JSON Lines round trip
    path = tmp_path / "r.jsonl"
    write_report(path, good, {"frames": len(gt["frames"]), "k": 2, "n": 3})
    header, recs = read_report(path)
    assert header["k"] == 2 and recs == json.loads(json.dumps(good))
    assert all(json.loads(line)["record"] for line in path.read_text().splitlines())


def test_cli_report_summary_and_sheets(bags, tmp_path, capsys):
    out, info, gt = bags
    recs = build_report(_oracle_frames(gt), k=2, n=3)
    path = tmp_path / "r.jsonl"
    header = {"frames": len(gt["frames"]), "k": 2, "n": 3, "drive_bag": info["drive"], "map_bag": info["map"],
              "output_bag": "", "ground_truth": info["sidecar"],
              "topics": {"live_image": "/camera/image_raw", "keyframe_image": "/map/camera/image_raw",
                         "change_mask": "change_mask", "keyframe_change_mask": "keyframe_change_mask"}}
    write_report(path, recs, header)
    assert main(["report", str(path), "--sheets", str(tmp_path / "sheets")]) == 0
    text = capsys.readouterr().out
    assert "precision 100 %" in text and "confirmed changes (" in text
    import cv2

    sheet = cv2.imread(str(tmp_path / "sheets" / "contact_sheet.png"))
    n_changes = sum(r["change"] for r in recs)
    assert sheet is not None and sheet.shape[0] > 160 * n_changes and sheet.shape[1] == 4 * 160
    assert len(list((tmp_path / "sheets").glob("change_*.png"))) == n_changes
    assert sheet[:, 2 * 160:3 * 160].std() > 10  # live crops from the drive bag, not blank tiles
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"record": "header"}\nnot json\n')
    assert main(["report", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.jsonl:2" in err and "Traceback" not in err

    # records missing a field the summary or the sheets read: FILE:LINE: field: message, exit 1
    rec = json.loads(json.dumps(next(r for r in recs if r["change"])))
    for broken, field in ((dict(rec, frames=[{k: v for k, v in rec["frames"][0].items() if k != "status"}]),
                           "frames[0].status: missing"),
                          ({k: v for k, v in rec.items() if k != "confirmed"}, "confirmed: missing"),
                          (dict(rec, first_stamp_ns="soon"), "first_stamp_ns: must be an integer")):
        bad.write_text(json.dumps(header) .replace('{', '{"record": "header", ', 1) + "\n"
                       + json.dumps(rec) + "\n" + json.dumps(broken) + "\n")
        assert main(["report", str(bad), "--no-sheets"]) == 1
        err = capsys.readouterr().err
        assert f"bad.jsonl:3: {field}" in err and "Traceback" not in err, err
