"""Where each stage's public weights live, under which licence, and what is known of them in advance.

A source is one downloadable set of weights (a Hugging Face model folder, a release file, a share);
a stage lists its sources in order of preference, the first being the one `fetch STAGE` and
`sharp-export --weights auto --download` take. A hash known in advance is pinned here (full sha256,
or torchvision's 8-hex-digit prefix in the file name); every other hash is recorded in the lock file at
the first download. Adding a source is one `Source(...)` entry.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from urllib.parse import quote, urlsplit

from export.weights import WeightsError
from runtime.stages import STAGES as REGISTRY

STAGES = tuple(name for name, s in REGISTRY.items() if s.weights_flags)  # the stages that take checkpoints


@dataclass(frozen=True)
class RemoteFile:
    """One file of a source. `names` are alternatives tried in order when the server has no such file
    (404): Intel/dpt-hybrid-midas's main branch holds only pytorch_model.bin, its PR branch safetensors."""

    names: tuple[str, ...]
    url: str  # template with {name} and, for revisioned sources, {revision}
    sha256: str | None = None  # pinned in advance (full hex digest)
    sha256_prefix: str | None = None  # pinned in advance: the start of the digest (torchvision's file names)
    size: str = "unknown"
    unpack: bool = False  # may be a zip/tar archive holding the checkpoint (a Nextcloud folder share)

    def url_for(self, name: str, revision: str | None) -> str:
        return self.url.format(name=name, revision=quote(revision or "", safe=""))


@dataclass(frozen=True)
class Source:
    name: str
    stage: str
    flag: str  # the sharp-export argument it fills (argparse dest)
    title: str
    home: str
    licence: str
    files: tuple[RemoteFile, ...]
    entry: str = "file"  # "folder": the (revision) folder; "file": the one file; "checkpoint": file or archive member
    revision: str | None = None  # default revision of a revisioned (Hugging Face) source
    variant: str | None = None  # detector architecture, or depth backend
    note: str = ""
    aliases: tuple[str, ...] = field(default=())  # other spellings of `variant` (depth backend names)

    @property
    def size(self) -> str:
        """The weights file's size (the last file; the others are small configs)."""
        return self.files[-1].size


def hf(repo: str, files: tuple[tuple[tuple[str, ...], str], ...]) -> tuple[RemoteFile, ...]:
    url = f"https://huggingface.co/{repo}/resolve/{{revision}}/{{name}}"
    return tuple(RemoteFile(names, url, size=size) for names, size in files)


SHARP_REPO = "https://github.com/wiktormucha/SHARP"
SHARP_LICENCE = f"unknown, see {SHARP_REPO}"
YOLOV7_RELEASE = "https://github.com/WongKinYiu/yolov7/releases/download/v0.1/{name}"
NEXTCLOUD = "https://cloud.cvl.tuwien.ac.at/s/{share}/download"


def share(token: str) -> tuple[RemoteFile, ...]:
    return (RemoteFile(("download",), NEXTCLOUD.format(share=token), unpack=True),)


SOURCES: dict[str, Source] = {s.name: s for s in (
    Source("dpt-hybrid-midas", "depth", "depth_weights", "DPT-Hybrid (MiDaS v3.0), the depth net SHARP uses",
           "https://huggingface.co/Intel/dpt-hybrid-midas", "Apache-2.0",
           hf("Intel/dpt-hybrid-midas", ((("config.json",), "about 10 kB"),
                                          (("model.safetensors", "pytorch_model.bin"), "about 490 MB"))),
           entry="folder", revision="main", variant="dpt-hybrid", aliases=("dpt", "dpt_hybrid", "midas"),
           note="main holds pytorch_model.bin (read with weights_only); --revision refs/pr/5 has model.safetensors"),
    Source("depth-anything-v2-small", "depth", "depth_weights", "Depth Anything V2 Small (second depth backend)",
           "https://huggingface.co/depth-anything/Depth-Anything-V2-Small-hf", "Apache-2.0",
           hf("depth-anything/Depth-Anything-V2-Small-hf", ((("config.json",), "about 1 kB"),
                                                            (("model.safetensors",), "about 99 MB"))),
           entry="folder", revision="main", variant="depth-anything-v2-small",
           aliases=("depth-anything-v2", "depth-anything", "da-v2", "dav2", "da2")),
    Source("sharp-pose", "pose", "pose_weights", "SHARP EffHandEgoNet3D, trained with pseudo-depth masking",
           SHARP_REPO, SHARP_LICENCE, share("xQZs8JiaDnqcL5d"), entry="checkpoint"),
    Source("sharp-pose-oracle-depth", "pose", "pose_weights", "SHARP EffHandEgoNet3D, masked with ground-truth depth",
           SHARP_REPO, SHARP_LICENCE, share("WbE7eaf2fzfaSNe"), entry="checkpoint"),
    Source("pose-no-sharp", "pose", "pose_weights", "EffHandEgoNet3D trained without SHARP masking (run with t = 0)",
           SHARP_REPO, SHARP_LICENCE, share("dyzAY3swx3HjWBs"), entry="checkpoint"),
    Source("efficientnet-v2-s", "pose", "backbone_weights", "torchvision EfficientNetV2-S ImageNet trunk only "
           "(the pose heads stay UNTRAINED)", "https://docs.pytorch.org/vision/stable/models/efficientnetv2.html",
           "BSD-3-Clause (torchvision; ImageNet's terms may apply to the weights)",
           (RemoteFile(("efficientnet_v2_s-dd5fe13b.pth",), "https://download.pytorch.org/models/{name}",
                       sha256_prefix="dd5fe13b", size="about 83 MB"),)),
    Source("yolov7-tiny", "detector", "detector_weights", "YOLOv7-tiny, COCO 80 classes (fine-tune for H2O)",
           "https://github.com/WongKinYiu/yolov7", "GPL-3.0",
           (RemoteFile(("yolov7-tiny.pt",), YOLOV7_RELEASE, size="about 12 MB"),), variant="yolov7-tiny"),
    Source("yolov7", "detector", "detector_weights", "YOLOv7, COCO 80 classes (fine-tune for H2O)",
           "https://github.com/WongKinYiu/yolov7", "GPL-3.0",
           (RemoteFile(("yolov7.pt",), YOLOV7_RELEASE, size="about 72 MB"),), variant="yolov7"),
    Source("sharp-action", "action", "action_weights", "SHARP action transformer on SHARP hand poses",
           SHARP_REPO, SHARP_LICENCE, share("pXBqjMRz2Qk4zG8"), entry="checkpoint",
           note="linked from the later versions of the authors' README; or train one: sharp-train action"),
)}

REVISION = re.compile(r"[A-Za-z0-9._-]+(/[A-Za-z0-9._-]+)*")


def stage_sources(stage: str) -> list[Source]:
    return [s for s in SOURCES.values() if s.stage == stage]


def default_source(stage: str) -> Source:
    return stage_sources(stage)[0]


def find(name: str) -> Source:
    if name not in SOURCES:
        raise WeightsError(f"unknown source {name!r}; choose from {', '.join(SOURCES)}")
    return SOURCES[name]


def check_revision(source: Source, revision: str | None) -> str | None:
    """The revision to use: the given one (validated: it names a cache folder too) or the source's default."""
    if revision is None:
        return source.revision
    if source.revision is None:
        raise WeightsError(f"{source.name} has no revisions (--revision applies to Hugging Face sources)")
    if not REVISION.fullmatch(revision) or any(p in (".", "..") for p in revision.split("/")):
        raise WeightsError(f"invalid revision {revision!r}: a branch, tag or commit such as main or refs/pr/5")
    return revision


def mirrored(url: str, mirror: str | None) -> str:
    """The URL on a mirror: MIRROR/<host>/<path>, the layout `wget -x` writes, so one mirror holds every source."""
    if not mirror:
        return url
    parts = urlsplit(url)
    query = f"?{parts.query}" if parts.query else ""
    return f"{mirror.rstrip('/')}/{parts.netloc}{parts.path}{query}"
