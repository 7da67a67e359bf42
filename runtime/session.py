"""Sessions the runtime can trust: the engine and provider asked for, the threads it may use, the file it expects.

Every model file is checked against `manifest.json` (stage, contract version, sha256) and against its own
metadata (stage, contract version, I/O names) before a single frame is run, so a stale, corrupt or
swapped file is one clear `RuntimeModelError`, not a wrong answer. The engine behind `--provider`
(`runtime.engines`: onnxruntime's cpu, cuda, tensorrt, or OpenVINO) asserts after building the session
that what runs is what was asked: onnxruntime silently falls back to CPU when a GPU provider cannot load,
OpenVINO picks bf16 by itself on AMX CPUs, and a user must hear of either instead.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.core import contract as C
from runtime.core.contract import RuntimeModelError
from runtime.core.facts import SOFT_ARGMAX

if TYPE_CHECKING:
    from runtime.engines.base import EngineOptions, EngineSession




# --- provider ----------------------------------------------------------------------------------------
def provider_list(choice: str) -> list[str]:
    """Check that `choice` can run here (any engine); the onnxruntime providers it uses, [] for other engines."""
    from runtime.engines import check_choice
    from runtime.engines.onnxruntime_engine import PROVIDERS
    from runtime.engines.onnxruntime_engine import provider_list as ort_providers

    check_choice(choice)
    return ort_providers(choice) if choice in PROVIDERS else []


# --- manifest ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Manifest:
    """manifest.json of a models folder: one entry per file name."""

    path: Path
    entries: dict[str, dict]
    doc: dict

    def entry_for_stage(self, stage: str) -> dict | None:
        """`<stage>.onnx` when listed (detector.onnx, not a variant such as detector_nms.onnx), else the first."""
        found = sorted((e for e in self.entries.values() if e.get("stage") == stage),
                       key=lambda e: (e.get("file") != f"{stage}.onnx", str(e.get("file"))))
        return found[0] if found else None


def read_manifest(models_dir: Path) -> Manifest:
    """manifest.json of a models folder; every entry's `file` must be a plain name inside that folder.

    Names are checked before any file is opened, so a manifest cannot make the runtime read (or print the
    hash of) a file elsewhere: no folders, no '..', no absolute paths, strings only.
    """
    from runtime.core.validate import (
        MANIFEST_FILE_CAP,
        InputFileError,
        ValidationError,
        plain_file_name,
        read_text_capped,
    )

    models_dir = Path(models_dir)
    if not models_dir.exists():
        raise RuntimeModelError(f"models folder {models_dir} does not exist (make one with sharp-export)")
    if not models_dir.is_dir():
        raise RuntimeModelError(f"models folder {models_dir} is not a folder")
    path = models_dir / C.MANIFEST_NAME
    if not path.exists():
        raise RuntimeModelError(f"{path} is missing; the models folder must be written by sharp-export")
    try:
        doc = json.loads(read_text_capped(path, MANIFEST_FILE_CAP, "manifest"))
        files = doc["files"]
        if not isinstance(files, list):
            raise TypeError
    except InputFileError as e:
        raise RuntimeModelError(str(e)) from None
    except (ValueError, KeyError, TypeError):
        raise RuntimeModelError(f"{path} is not a valid sharp-edge manifest (expected JSON with a files list)") from None
    entries: dict[str, dict] = {}
    for k, e in enumerate(files):
        if not isinstance(e, dict) or "file" not in e:
            raise RuntimeModelError(f"{path}: files[{k}] is not an entry with a \"file\" name")
        try:
            name = plain_file_name(e["file"])
        except ValidationError as err:
            raise RuntimeModelError(f"{path}: files[{k}] \"file\" {err}") from None
        if name in entries:
            raise RuntimeModelError(f"{path}: lists {name} twice")
        entries[name] = dict(e)
    return Manifest(path=path, entries=entries, doc=doc)


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


# --- sessions --------------------------------------------------------------------------------------------
@dataclass
class StageSession:
    """One checked session (any engine): the stage it runs, its metadata facts and where it came from."""

    stage: str
    path: Path
    session: EngineSession  # onnxruntime's InferenceSession or an engine's session of the same shape
    sha256: str
    metadata: dict[str, str]
    facts: dict
    manifest_entry: dict
    providers: list[str] = field(default_factory=list)
    engine: dict = field(default_factory=dict)  # name, version, device, inference precision, cache

    @property
    def untrained(self) -> bool:
        return self.metadata.get(C.META_UNTRAINED, "false") == "true"

    def run(self, feeds: dict, names: list[str] | None = None) -> dict:
        """Outputs by name (all, or `names`); interruptible by SIGINT/SIGTERM under `runtime.interrupt`."""
        from runtime.interrupt import run_session

        names = names or [o.name for o in self.session.get_outputs()]
        return dict(zip(names, run_session(self.session, names, feeds)))

    def describe(self) -> dict:
        return {
            "file": self.path.name,
            "sha256": self.sha256,
            "contract_version": self.metadata.get(C.META_CONTRACT),
            "weights": self.metadata.get(C.META_WEIGHTS),
            "untrained": self.untrained,
            "precision": self.metadata.get(C.META_PRECISION, "fp32"),
            "providers": self.providers,
            "engine": self.engine,
        }

    @property
    def reduced_precision(self) -> bool:
        """An fp32 file computed below fp32 by its engine (OpenVINO bf16): judged by drift, not parity, bounds."""
        file_precision = self.metadata.get(C.META_PRECISION, "fp32")
        return file_precision == "fp32" and self.engine.get("inference_precision", "fp32") != "fp32"

    @property
    def judge(self) -> str:
        """How its canary is judged (runtime.verify.judged_bounds): "drift" for a reduced-precision engine;
        "engine" for a file older than 1.2's order-robust soft-argmax on an fp32 engine other than the
        exporter's onnxruntime (its uv/xyz may move with the engine's summation order); else "recorded"."""
        if self.reduced_precision:
            return "drift"
        if self.engine.get("name", "onnxruntime") == "onnxruntime":
            return "recorded"
        if self.stage not in ("pose", "frame"):
            return "recorded"
        pose = self.facts.get("pose", {}) if self.stage == "frame" else self.facts
        return "recorded" if pose.get("soft_argmax") == SOFT_ARGMAX else "engine"


def _check_manifest_entry(path: Path, stage: str, entry: dict | None, digest: str) -> dict:
    if entry is None:
        raise RuntimeModelError(f"{path.name} is not listed in {C.MANIFEST_NAME}; re-export the models folder")
    if entry.get("stage") != stage:
        raise RuntimeModelError(
            f"{path.name}: {C.MANIFEST_NAME} lists it as stage {entry.get('stage')!r}, expected {stage!r}"
        )
    version = str(entry.get("contract_version", ""))
    try:
        same = C.major(version) == C.major(C.CONTRACT_VERSION)
    except ValueError:
        same = False
    if not same:
        raise RuntimeModelError(
            f"{path.name}: contract version {version!r} in {C.MANIFEST_NAME}, this runtime speaks "
            f"{C.CONTRACT_VERSION}; re-export with a matching sharp-export"
        )
    if entry.get("sha256") != digest:
        raise RuntimeModelError(
            f"{path.name}: sha256 {digest[:12]}... does not match {C.MANIFEST_NAME} "
            f"({str(entry.get('sha256'))[:12]}...); the file was changed or corrupted after export"
        )
    return entry


def _check_metadata(path: Path, stage: str, meta: dict[str, str], sess: EngineSession) -> dict:
    missing = [k for k in C.REQUIRED_META if k not in meta]
    if missing:
        raise RuntimeModelError(f"{path.name}: not a sharp-edge model (metadata lacks {', '.join(missing)})")
    if meta[C.META_STAGE] != stage:
        raise RuntimeModelError(f"{path.name}: metadata says stage {meta[C.META_STAGE]!r}, expected {stage!r}")
    try:
        same = C.major(meta[C.META_CONTRACT]) == C.major(C.CONTRACT_VERSION)
    except ValueError:
        same = False
    if not same:
        raise RuntimeModelError(
            f"{path.name}: contract version {meta[C.META_CONTRACT]!r}, this runtime speaks {C.CONTRACT_VERSION}"
        )
    try:
        facts = json.loads(meta[C.META_FACTS])
    except ValueError:
        raise RuntimeModelError(f"{path.name}: metadata {C.META_FACTS} is not valid JSON") from None
    want = C.STAGES[stage]
    got_in = [i.name for i in sess.get_inputs()]
    got_out = [o.name for o in sess.get_outputs()]
    need_in = [t.name for t in want.inputs]
    need_out = [t.name for t in want.outputs]
    if got_in[: len(need_in)] != need_in or any(n not in got_out for n in need_out):
        raise RuntimeModelError(
            f"{path.name}: inputs {got_in} / outputs {got_out} do not match the {stage} contract "
            f"(inputs {need_in}, outputs {need_out})"
        )
    return facts


def open_stage(models_dir: Path, stage: str, manifest: Manifest, provider: str, threads: int,
               file_name: str | None = None, options: EngineOptions | None = None) -> StageSession:
    """Check and open `<stage>.onnx` (or the manifest's file for that stage) with the engine behind
    `provider` (`runtime.engines`, with `options`); raises RuntimeModelError."""
    from runtime.engines import open_model

    entry = manifest.entry_for_stage(stage)
    name = file_name or (entry["file"] if entry else f"{stage}.onnx")
    from runtime.core.validate import ValidationError, plain_file_name

    try:
        plain_file_name(name)
    except ValidationError as err:
        raise RuntimeModelError(f"{stage} model file {err}") from None
    path = Path(models_dir) / name
    if not path.exists():
        raise RuntimeModelError(f"{path} is missing (export it with sharp-export --stages {stage})")
    if not path.is_file():  # a folder, a device, a FIFO: never read (or hash) one
        raise RuntimeModelError(f"{path} is not a regular file")
    try:
        digest = sha256_file(path)
    except OSError as e:
        raise RuntimeModelError(f"{path}: cannot read ({e.strerror})") from None
    entry = _check_manifest_entry(path, stage, manifest.entries.get(name), digest)
    opened = open_model(path, provider, threads, options, digest, Path(models_dir))
    facts = _check_metadata(path, stage, opened.metadata, opened.session)
    return StageSession(stage=stage, path=path, session=opened.session, sha256=digest, metadata=opened.metadata,
                        facts=facts, manifest_entry=entry, providers=opened.providers, engine=opened.engine)
