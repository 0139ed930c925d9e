"""Peak memory and time of the issue 17 resource attacks against a source tree (before / after a fix).

    python bench/attack_memory.py [--tree /work/main] [--only box,jpeg,bomb,frame]

Crafts the inputs here (test/attacks.py), then runs each attack in a fresh Python process importing
``objcd_ros`` from ``--tree`` (default: this checkout) and prints the child's peak RSS
(``VmHWM`` of /proc/self/status), its wall time and what it returned. Only API that
exists on main and here is used, so the same command measures both.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "test"))

PRELUDE = """
import json, re, sys, time
t0 = time.perf_counter()
import numpy as np
def done(what):  # VmHWM: the peak RSS of this process image (ru_maxrss would include the parent's before exec)
    hwm = int(re.search(r"VmHWM:\s+(\d+)", open("/proc/self/status").read()).group(1))
    print(json.dumps({"peak_rss_mb": round(hwm / 1024, 1),
                      "seconds": round(time.perf_counter() - t0, 2), "result": what}))
"""

PIPE = """
import torch
torch.set_num_threads(1)
from objcd_ros.pipeline import ChangePipeline, ExternalDetections, Frame, PipelineConfig, load_model
model = load_model(warn=lambda s: None).model
K = np.array([[300, 0, 320], [0, 300, 240], [0, 0, 1]], float)
"""

ATTACKS = {
    # no attack: the model loaded and one ordinary 640x480 frame processed (what every pipeline attack adds to)
    "baseline": PIPE + """
img = (np.arange(480 * 640 * 3) % 251).astype(np.uint8).reshape(480, 640, 3)
p = ChangePipeline(model, PipelineConfig())
p.add_keyframe(Frame(1, "map", img, K, np.eye(4)))
out = p.process(Frame(2, "cam", img, K, np.eye(4)))
done(f"ok={out.ok}")
""",
    # item 1: one finite 20000 x 20000 external box on a 640x480 frame
    "box": PIPE + """
img = (np.arange(480 * 640 * 3) % 251).astype(np.uint8).reshape(480, 640, 3)
boxes = np.array([[10, 10, 200, 200], [-9680, -9760, 10320, 10240]], np.float32)
dets = ExternalDetections(boxes, ["car", "car"], [0.9, 0.8])
p = ChangePipeline(model, PipelineConfig(detection_source="external"))
p.add_keyframe(Frame(1, "map", img, K, np.eye(4), dets))
t0 = time.perf_counter()
out = p.process(Frame(2, "cam", img, K, np.eye(4), dets))
done(f"ok={out.ok}, clipped={getattr(p, 'clipped_detections', 'n/a')}")
""",
    # item 2: a 66 kB JPEG whose SOF (20000 x 20000) sits after a 64 KiB APP1 segment, as a CompressedImage
    "jpeg": """
from types import SimpleNamespace
try:
    from objcd_ros.pipeline.messages import compressed_to_bgr  # after the house refactor
except ImportError:
    from objcd_ros.ros.convert import compressed_to_bgr
data = open(sys.argv[1], "rb").read()
try:
    img = compressed_to_bgr(SimpleNamespace(format="jpeg", data=data))
    done(f"decoded {img.shape}")
except Exception as exc:
    done(f"{type(exc).__name__}: {str(exc)[:120]}")
""",
    # item 3: a 33 kB MCAP whose zstd chunk declares one 1 GiB message
    "bomb": """
from objcd_ros.bags.reader import BagReader
try:
    r = BagReader(sys.argv[1])
    n = sum(1 for _ in r.messages(lost=True))
    done(f"{n} messages/lost; problem: {(r.problem or '')[:140]}")
except Exception as exc:
    done(f"{type(exc).__name__}: {str(exc)[:120]}")
""",
    # item 5: an 8000 x 8000 live frame (the model's own detector)
    "frame": PIPE + """
kf = (np.arange(480 * 640 * 3) % 251).astype(np.uint8).reshape(480, 640, 3)
p = ChangePipeline(model, PipelineConfig())
p.add_keyframe(Frame(1, "map", kf, K, np.eye(4)))
big = np.ascontiguousarray(np.tile(kf, (17, 13, 1))[:8000, :8000])
out = p.process(Frame(2, "cam", big, K, np.eye(4)))
done(f"ok={out.ok} " + ("" if out.ok else str(out)[:100]))
""",
}


def craft(tmp: Path) -> dict:
    from attacks import jpeg_late_sof, zstd_chunk_bomb

    (tmp / "late_sof.jpg").write_bytes(jpeg_late_sof(20000, 20000))
    zstd_chunk_bomb(tmp / "bomb.mcap")
    return {"jpeg": [str(tmp / "late_sof.jpg")], "bomb": [str(tmp / "bomb.mcap")]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default=str(HERE.parent), help="source tree whose objcd_ros is measured")
    ap.add_argument("--only", default=",".join(ATTACKS), help="comma-separated attacks")
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(Path(args.tree).resolve()), OMP_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as d:
        argv = craft(Path(d))
        for name in args.only.split(","):
            out = subprocess.run([sys.executable, "-c", PRELUDE + ATTACKS[name], *argv.get(name, [])], env=env,
                                 capture_output=True, text=True, timeout=1800, cwd=args.tree)
            line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
            res = json.loads(line) if line.startswith("{") else {"error": (out.stderr.strip().splitlines() or ["?"])[-1]}
            print(f"{name:6s} {json.dumps(res)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
