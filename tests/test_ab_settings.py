"""kernels.ab_settings: two TrackerSettings on one dataset, side by side."""
import json

import pytest

from kernels import ab_settings

from .conftest import synth_dataset


def test_same_settings_give_the_same_run_and_a_change_is_seen(cpu, tmp_path_factory, tmp_path, capsys):
    """Side a and side b with settings that mean the same (b sets lost_frames to its default)
    track alike frame for frame: both runs of a seed share its random streams, so the tool
    compares settings, not luck. A change that acts on every frame (no local half in the
    sampling) shows up on b; --start-shift adds a third run from a moved true start."""
    data = synth_dataset(tmp_path_factory, "ab_settings", frames=3)
    small = ["--particles", "8", "--generations", "3", "--tile", "16", "--frames", "3", "--arch", "cpu"]
    out = tmp_path / "same.json"
    assert ab_settings.main([str(data), "--set", "lost_frames=3", "--init", "true", "--seeds", "0",
                             "--json", str(out), *small]) == 0
    recs = json.loads(out.read_text())["records"]
    assert [r["side"] for r in recs] == ["a", "b"]
    assert recs[0]["per_frame_mm"] == recs[1]["per_frame_mm"]
    out = tmp_path / "changed.json"
    assert ab_settings.main([str(data), "--set", "refine_share=0", "--init", "true",
                             "--seeds", "0", "--start-shift", "5", "--json", str(out), *small]) == 0
    recs = json.loads(out.read_text())["records"]
    assert [r["side"] for r in recs] == ["a", "b", "a, true start +5 mm"]
    assert recs[0]["per_frame_mm"] != recs[1]["per_frame_mm"]
    assert recs[0]["per_frame_mm"] != recs[2]["per_frame_mm"]
    assert "mean over seeds" in capsys.readouterr().out


@pytest.mark.parametrize("args, says", [
    (["--set", "no_such_field=1"], "expected NAME=VALUE"),
    (["--set", "init_judge_passes=0"], "init_judge_passes must be a positive integer"),
    (["--frames", "99"], "--frames must be in 1..3"),  # the last --frames wins
    (["--tile", "0"], "--tile >= 1"),
])
def test_bad_input_exits_2_with_the_reason(cpu, tmp_path_factory, capsys, args, says):
    data = synth_dataset(tmp_path_factory, "ab_settings_bad", frames=3)
    with pytest.raises(SystemExit) as e:
        ab_settings.main([str(data), "--arch", "cpu", "--frames", "3", *args])
    assert e.value.code == 2 and says in capsys.readouterr().err


def test_a_folder_that_is_not_a_dataset_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        ab_settings.main([str(tmp_path / "nowhere")])
    assert e.value.code == 2 and "dataset folder not found" in capsys.readouterr().err
