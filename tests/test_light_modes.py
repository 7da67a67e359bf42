"""Light modes: --every K and --action-only compute only the frames they should and hold the rest."""

from __future__ import annotations

import json

import pytest

from runtime.cli import main
from runtime.core.frame_vector import sample_indices
from runtime.light import FrameSchedule, planned_frames
from runtime.windows import Segment
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, tiny_models


def test_every_k_schedule():
    s = FrameSchedule(every=4)
    assert [i for i in range(10) if s.compute(i, first=i == 0)] == [0, 4, 8]


def test_action_only_plans_exactly_the_sampled_frames():
    # 32 frames, windows of 8 every 4: [0-7], [4-11], ..., [24-31]; 8-frame windows sample floor(i*8/20)
    s = FrameSchedule(action_only=True, clip_length=20, window=8, stride=4, frame_count=32)
    assert s.planned == set(range(32))  # an 8-frame window samples all of its frames
    s = FrameSchedule(action_only=True, clip_length=20, window=64, stride=32, frame_count=200)
    want = set()
    for start in (0, 32, 64, 96, 128):
        want |= {start + int(i) for i in sample_indices(64)}
    want |= {160 + int(i) for i in sample_indices(40)}  # the closing window 160..199
    assert s.planned == want and len(want) < 200 * 0.6


def test_streaming_rule_equals_planned_rule_on_full_windows():
    planned = FrameSchedule(action_only=True, window=64, stride=32, frame_count=10_000)
    live = FrameSchedule(action_only=True, window=64, stride=32)  # unknown length: a camera
    assert not live.exact
    full = range(0, 9_950)  # before the closing window, both must agree exactly
    assert [i for i in full if live.compute(i, False)] == [i for i in full if planned.compute(i, False)]


def test_segments_plan():
    segs = [Segment(10, 109), Segment(200, 209)]
    assert planned_frames(segs, 20) == {10 + int(i) for i in sample_indices(100)} | {
        200 + int(i) for i in sample_indices(10)}


@pytest.mark.parametrize("flags, computed", [(["--every", "5"], 7), (["--action-only"], None)])
def test_sharp_run_light_modes_mark_held_frames(tmp_path, flags, computed):
    models = tiny_models().models_dir
    out = tmp_path / "out"
    rc = main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(models), "--out", str(out),
               *flags])
    assert rc == 0
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    summary = json.loads((out / "summary.json").read_text())
    held = [f for f in frames if f["held"]]
    fresh = [f for f in frames if not f["held"]]
    if computed is not None:
        assert [f["index"] for f in fresh] == [0, 5, 10, 15, 20, 25, 30] and len(fresh) == computed
    else:  # 32 frames < one 64-frame window: the closing window 0..31 samples floor(i*32/20), 20 frames
        want = sorted({int(i) for i in sample_indices(32)})
        assert len(want) == 20 and [f["index"] for f in fresh] == want
        assert summary["light_mode"]["planned_frames"] == 20
    assert summary["light_mode"]["frames_computed"] == len(fresh)
    assert summary["latency"]["pose"]["count"] == len(fresh)
    for f in held:  # a held frame repeats the frame it was held from
        src = frames[f["held_from"]]
        assert f["hands"] == src["hands"] and f["object"] == src["object"]


def test_every_must_be_positive(tmp_path, capsys):
    rc = main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(tmp_path), "--every", "0"])
    err = capsys.readouterr().err
    assert rc != 0 and "--every must be at least 1" in err and "Traceback" not in err
