"""The JSON lines a run writes: one record a frame (frames.jsonl) and one an action window (actions.jsonl)."""

from __future__ import annotations

import numpy as np

from runtime.core.facts import HANDS, JOINTS_PER_HAND
from runtime.models import ActionResult, DetectedObject, Hands
from runtime.windows import Segment


def frame_record(index: int, timestamp: float, hands: Hands, xyz_mm: np.ndarray,
                 obj: DetectedObject | None) -> dict:
    """Both hands (presence, 2D joints, undistorted 3D joints) and the object of one frame, rounded for JSON."""
    def r(a: np.ndarray, nd: int = 4) -> list:
        return np.round(a.astype(np.float64), nd).tolist()

    record: dict = {"index": index, "timestamp": round(float(timestamp), 6), "hands": {}}
    for h, name in enumerate(HANDS):
        j = slice(h * JOINTS_PER_HAND, (h + 1) * JOINTS_PER_HAND)
        record["hands"][name] = {
            "presence": round(float(hands.presence[h]), 6),
            "present": bool(hands.present[h]),
            "uv": r(hands.uv[j]),
            "xyz_mm": r(xyz_mm[j]),
        }
    record["object"] = None if obj is None else {
        "box_xyxy": r(obj.box_xyxy, 2), "label_id": obj.object_id, "name": obj.name, "score": round(obj.score, 6),
    }
    return record


def action_record(seg: Segment, frames: np.ndarray, result: ActionResult, source: str, truncated: bool) -> dict:
    """One classified window: its frame range, the frames sampled from it, the top class and the top five."""
    record = {
        "start": seg.start, "end": seg.end, "source": source, "frames": frames.tolist(),
        "label_id": result.label_id, "h2o_action_label": result.label_id + 1, "name": result.name,
        "probability": round(result.probability, 6),
        "top5": [{"label_id": i, "name": n, "probability": round(p, 6)} for i, n, p in result.top5],
    }
    if seg.id is not None:
        record["segment_id"] = seg.id
    if seg.label is not None:
        record["gt_h2o_action_label"] = seg.label
    if truncated:
        record["truncated"] = True
    return record
