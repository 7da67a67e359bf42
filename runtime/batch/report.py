"""The batch's one report (`batch.json`, `batch.csv`, both written atomically) and its progress line.

Per input: status (done, skipped: already complete, failed, interrupted: not finished when the batch
was stopped), frames, actions, the input's own fps, wall time, the error line sharp-run printed. Totals:
counts per status, frames and actions run now and including skipped inputs, the batch's wall time and
aggregate throughput (frames run now / wall time: what the machine or cluster delivered), and the sum
of the inputs' wall times (busy time; frames / busy time is the throughput of one job).
batch.csv holds one row per input and a last `TOTAL` row.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path
from typing import TextIO

from runtime.core.atomic import atomic_write_text
from runtime.progress import BAR_WIDTH, StatusLine, format_seconds

REPORT_JSON = "batch.json"
REPORT_CSV = "batch.csv"
REPORT_FORMAT = "sharp-batch report"
STATUSES = ("done", "skipped", "failed", "interrupted")
CSV_COLUMNS = ("name", "status", "frames", "actions", "fps", "wall_s", "error", "input", "intrinsics", "output",
               "worker")


def totals(rows: list[dict], wall_s: float) -> dict:
    ran = [r for r in rows if r["status"] == "done"]
    frames = sum(r["frames"] or 0 for r in ran)
    busy = sum(r["wall_s"] or 0.0 for r in rows if r["status"] in ("done", "failed"))
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in STATUSES}
    return {
        "inputs": len(rows),
        **counts,
        "frames": frames,
        "actions": sum(r["actions"] or 0 for r in ran),
        "frames_including_skipped": sum(r["frames"] or 0 for r in rows if r["status"] in ("done", "skipped")),
        "wall_s": wall_s,
        "frames_per_second": frames / wall_s if wall_s > 0 and frames else None,
        "busy_s": busy,
        "frames_per_second_per_job": frames / busy if busy > 0 and frames else None,
    }


def build(rows: list[dict], meta: dict, wall_s: float, extra: dict | None = None) -> dict:
    rows = sorted(rows, key=lambda r: r["index"])
    return {"format": REPORT_FORMAT, "version": 1, **meta, "totals": totals(rows, wall_s),
            "failed": [{"name": r["name"], "error": r["error"]} for r in rows if r["status"] == "failed"],
            "inputs": [{k: v for k, v in r.items() if k != "index"} for r in rows], **(extra or {})}


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    return str(value)


def csv_text(report: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in report["inputs"]:
        w.writerow([_cell(r.get(c)) for c in CSV_COLUMNS])
    t = report["totals"]
    summary = ", ".join(f"{t[s]} {s}" for s in STATUSES if t[s])
    w.writerow([_cell(v) for v in ("TOTAL", summary, t["frames"], t["actions"], t["frames_per_second"], t["wall_s"],
                                   "", "", "", report.get("out_dir", ""), "")])
    return buf.getvalue()


def write(out_dir: Path, report: dict) -> tuple[Path, Path]:
    """batch.json and batch.csv, each whole or not at all."""
    out_dir = Path(out_dir)
    doc = json.dumps(report, indent=2, allow_nan=False, default=str) + "\n"
    return atomic_write_text(out_dir / REPORT_JSON, doc), atomic_write_text(out_dir / REPORT_CSV, csv_text(report))


class BatchProgress(StatusLine):
    """`[####....] 3/10 inputs (1 failed), 1234/5000 frames, 2.1 fps, 0:40 left` on stderr, redrawn <= 4x/s."""

    def __init__(self, inputs: int, frames: int | None, enabled: bool, stream: TextIO | None = None,
                 interval: float = 0.25) -> None:
        super().__init__(enabled, stream, interval)
        self.inputs = inputs
        self.frames_total = frames
        self.finished = 0
        self.failed = 0
        self.frames_done = 0  # of finished inputs
        self.in_flight: dict[int, int] = {}  # job index -> frames so far

    def frames(self, index: int, done: int) -> None:
        self.in_flight[index] = done
        self.redraw()

    def finished_input(self, row: dict) -> None:
        self.in_flight.pop(row["index"], None)
        self.finished += 1
        self.failed += row["status"] == "failed"
        self.frames_done += row.get("frames") or 0
        self.redraw(force=True)

    def line(self) -> str:
        elapsed = time.monotonic() - self.start
        done = self.frames_done + sum(self.in_flight.values())
        fps = done / elapsed if elapsed > 0 else 0.0
        total = self.frames_total
        frac = self.finished / self.inputs if self.inputs else 1.0
        if total:
            frac = min(max(done / total, 0.0), 1.0)
        filled = int(frac * BAR_WIDTH)
        failed = f" ({self.failed} failed)" if self.failed else ""
        frames = f"{done}/{total} frames" if total else f"{done} frames"
        left = ""
        if total and fps > 0:
            left = f", {format_seconds(max(0, total - done) / fps)} left"
        return (f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {self.finished}/{self.inputs} inputs{failed}, "
                f"{frames}, {fps:.1f} fps{left}")
