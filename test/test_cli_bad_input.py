"""Bad input to the objcd CLI: one clear line naming the problem, non-zero exit, no traceback."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros import imageio
from objcd_ros.imageio import read_image


def _png(tmp_path: Path, name: str = "a.png", size=(64, 48)) -> Path:
    img = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3)).astype(np.uint8)
    p = tmp_path / name
    assert cv2.imwrite(str(p), img)
    return p


def _png_claiming(tmp_path: Path, w: int, h: int) -> Path:
    """A valid small PNG whose IHDR (with a correct CRC) claims w x h pixels."""
    data = bytearray(_png(tmp_path, "src.png").read_bytes())
    ihdr = bytearray(data[12:29])  # chunk type + 13 data bytes
    ihdr[4:12] = struct.pack(">II", w, h)
    data[12:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(ihdr)))
    p = tmp_path / "huge.png"
    p.write_bytes(bytes(data))
    return p


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "objcd_ros.cli", *argv], capture_output=True,
                          text=True, timeout=120)


def _one_line_error(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode != 0, out.stdout
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_png_claiming_100000_squared_pixels_is_refused_in_one_line(tmp_path):
    huge = _png_claiming(tmp_path, 100000, 100000)
    assert imageio.header_size(huge.read_bytes()) == (100000, 100000)
    out = _run("fundamental", str(huge), str(_png(tmp_path)))
    _one_line_error(out, "huge.png", "100000x100000")


def test_header_sizes_of_png_jpeg_bmp(tmp_path):
    img = np.zeros((37, 53, 3), np.uint8)
    for ext in (".png", ".jpg", ".bmp"):
        ok, buf = cv2.imencode(ext, img)
        assert ok and imageio.header_size(buf.tobytes()) == (53, 37), ext
    assert imageio.header_size(b"not an image") is None


def test_existing_but_undecodable_files_are_not_called_missing(tmp_path):
    good = _png(tmp_path)
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"hello" * 100)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for p in (truncated, garbage, empty, tmp_path):
        with pytest.raises(ValueError, match=p.name) as info:
            read_image(p)
        assert not isinstance(info.value, FileNotFoundError)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_image(tmp_path / "nope.png")
    out = _run("fundamental", str(truncated), str(good))
    _one_line_error(out, "truncated.png", "cannot decode")  # and no OpenCV "[ WARN]" line


def test_read_image_still_reads_what_imread_reads(tmp_path):
    p = _png(tmp_path, size=(31, 17))
    np.testing.assert_array_equal(read_image(p), cv2.imread(str(p)))
    grey16 = (np.arange(17 * 31, dtype=np.uint16).reshape(17, 31) * 50)
    cv2.imwrite(str(tmp_path / "g.png"), grey16)
    np.testing.assert_array_equal(read_image(tmp_path / "g.png", cv2.IMREAD_UNCHANGED), grey16)


@pytest.mark.parametrize("flag,value", [("--threshold", "-1"), ("--threshold", "0"),
                                        ("--threshold", "nan"), ("--max-features", "0"),
                                        ("--max-features", "-5"), ("--max-features", "3")])
def test_fundamental_validates_ranges(tmp_path, capsys, flag, value):
    a, b = _png(tmp_path, "a.png"), _png(tmp_path, "b.png")
    assert main(["fundamental", str(a), str(b), flag, value]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err


def _fake_weights(tmp_path: Path) -> Path:
    """Paths that exist: the F checks must fail before the weights are even opened."""
    w = tmp_path / "m.safetensors"
    w.write_bytes(b"")
    w.with_suffix(".yaml").write_text("{}\n")
    return w


@pytest.mark.parametrize("content,needle", [
    ('{"G": 1}', 'key "F"'),
    ('{"F": [[1, 2, 3], [4, 5, 6]', "not valid JSON"),
    ('{"F": [[NaN, 0, 0], [0, 1, 0], [0, 0, 1]]}', "NaN"),
    ('[[0, 0, 0], [0, 0, 0], [0, 0, 0]]', "all zeros"),
    ('{"F": [[1, 2], [3, 4]]}', "3x3"),
    ('{"F": [["a", 0, 0], [0, 1, 0], [0, 0, 1]]}', "numbers"),
])
def test_detect_changes_refuses_bad_fundamental_files(tmp_path, capsys, content, needle):
    a, b = _png(tmp_path, "a.png"), _png(tmp_path, "b.png")
    f = tmp_path / "F.json"
    f.write_text(content)
    rc = main(["detect-changes", str(a), str(b), "--weights", str(_fake_weights(tmp_path)),
               "--fundamental", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert needle in err[0] and "F.json" in err[0], err


def test_detect_changes_checks_paths_before_importing_torch(tmp_path):
    a = _png(tmp_path)
    code = ("import sys; from objcd_ros.cli import main; "
            f"rc = main(['detect-changes', {str(a)!r}, {str(a)!r}, '--weights', {str(tmp_path / 'no.safetensors')!r}]); "
            "print('torch' in sys.modules); sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "no.safetensors" in out.stderr, out.stderr
    assert out.stdout.strip() == "False"
    w = tmp_path / "w.safetensors"
    w.write_bytes(b"")
    out = _run("detect-changes", str(a), str(a), "--weights", str(w))
    _one_line_error(out, "w.yaml")


@pytest.mark.parametrize("flag,name,needle", [("--live-mask", "no/such/dir/m.png", "does not exist"),
                                              ("--keyframe-mask", "m.xyz", "cannot write")])
def test_detect_changes_checks_mask_outputs_first(tmp_path, capsys, flag, name, needle):
    a = _png(tmp_path)
    rc = main(["detect-changes", str(a), str(a), "--weights", str(_fake_weights(tmp_path)), flag, str(tmp_path / name)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and needle in err[0] and flag in err[0], err


def test_synth_bag_refuses_a_missing_parent_folder(tmp_path, capsys):
    out = tmp_path / "no" / "such" / "bag"
    assert main(["synth-bag", "--out", str(out), "--live-frames", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0], err
    assert not (tmp_path / "no").exists()


def test_cli_reports_os_errors_in_one_line(tmp_path, capsys):
    a = _png(tmp_path)
    d = tmp_path / "dir.json"
    d.mkdir()
    rc = main(["detect-changes", str(a), str(a), "--weights", str(_fake_weights(tmp_path)), "--fundamental", str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "dir.json" in err[0], err
    json.dumps(err)  # plain text
