"""apps.observability: which finger errors the views can see."""
import csv
import json

import numpy as np

from apps import observability
from taichand import pose as P
from taichand.camera import CameraRig
from taichand.synth import SceneRenderer, motion


def test_finger_swap_pixels_sees_a_moved_finger_and_not_a_still_one(cpu, model):
    scene = SceneRenderer(model, CameraRig.ring(2, width=96, height=72))
    truth = motion(40)[30]
    assert list(observability.finger_swap_pixels(scene, truth, truth)) == [-1] * 5
    bent = truth.copy()
    fs = P.finger_slice("index")
    bent[fs.start] = P.UPPER[fs.start]  # the index's base flexion to its limit: a big, visible move
    swap = observability.finger_swap_pixels(scene, truth, bent)
    assert swap[1] > 20 and all(swap[f] == -1 for f in (0, 2, 3, 4)), swap
    tiny = truth.copy()
    tiny[fs.start + 3] += 1e-4  # far below a pixel: the same picture
    assert observability.finger_swap_pixels(scene, truth, tiny)[1] == 0


def test_run_writes_frames_and_summary(cpu, tmp_path, capsys):
    out = tmp_path / "obs"
    rc = observability.main(["--views", "1", "--depth", "--frames", "2", "--particles", "8", "--generations", "2",
                             "--tile", "24", "--arch", "cpu", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 2 and {"E_true", "thumb_mm", "little_swap_px"} <= set(rows[0])
    assert all(np.isfinite(float(r["E_true"])) and float(r["E_true"]) >= 0 for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["fingers"]) == set(observability.FINGERS) and summary["frames"] == 2
    assert "hidden frames" in capsys.readouterr().out
    assert observability.main(["--views", "9", "--out", str(tmp_path / "bad")]) == 2
