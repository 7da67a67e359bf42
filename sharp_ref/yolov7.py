"""YOLOv7 and YOLOv7-tiny, the detector SHARP takes the manipulated object's box and label from.

Written from the published architecture (WongKinYiu/yolov7 `cfg/{training,deploy}/yolov7{,-tiny}.yaml`)
so that official checkpoints load key for key: `model.<row>.…` with one child of an `nn.Sequential` per
cfg row. Two forms per variant: *training* (IDetect head with implicit layers, `ia.*`/`im.*`) and
*deploy* (Detect head, the released-weights form). `fuse()` folds conv+BN, RepConv branches and the
implicit layers the way the official `Model.fuse()` does, so a fused state dict loads too.

This module holds the cfg tables, the row-graph model and its builder; the blocks are in
`sharp_ref.yolov7_blocks`, the heads and box decoding in `sharp_ref.yolov7_head`, the untrained
initialisation in `sharp_ref.yolov7_init`.

In eval mode `forward` returns the official inference output: decoded pre-NMS predictions
(B, N, 5 + nc) = (cx, cy, w, h in input pixels, objectness, class scores), rows P3, P4, P5 and within
a level (anchor, y, x). In train mode it returns the raw levels (B, 3, ny, nx, 5 + nc) for a loss.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Sequence

import torch
from torch import nn

from runtime.core.facts import H2O_OBJECTS
from sharp_ref.yolov7_blocks import MP, SP, SPPCSPC, Concat, Conv, RepConv
from sharp_ref.yolov7_head import Detect, IDetect
from sharp_ref.yolov7_init import init_untrained

VARIANTS: tuple[str, ...] = ("yolov7", "yolov7-tiny")
FORMS: tuple[str, ...] = ("training", "deploy")
HEAD_ROW: dict[str, int] = {"yolov7-tiny": 77, "yolov7": 105}
# Default anchors in pixels, (w, h) per anchor, levels P3/P4/P5. A checkpoint's buffers override these.
DEFAULT_ANCHORS: dict[str, tuple[tuple[tuple[int, int], ...], ...]] = {
    "yolov7-tiny": (((10, 13), (16, 30), (33, 23)), ((30, 61), (62, 45), (59, 119)),
                    ((116, 90), (156, 198), (373, 326))),
    "yolov7": (((12, 16), (19, 36), (40, 28)), ((36, 75), (76, 55), (72, 146)),
               ((142, 110), (192, 243), (459, 401))),
}

Source = int | list[int]  # a cfg row's `from`: -1 (previous row), a row index, or a list of them


class YOLOv7(nn.Module):
    """Rows of the official cfg in an `nn.Sequential` named `model`; each row knows its `f` (from) and `i`."""

    def __init__(self, rows: list[tuple[Source, nn.Module]], variant: str, nc: int, form: str,
                 names: Sequence[str] | None = None):
        super().__init__()
        self.variant = variant
        self.nc = nc
        self.form = form
        self.names = list(names) if names is not None else default_names(nc)
        self.model = nn.Sequential()
        self._sources: list[int | list[int]] = []
        needed: set[int] = set()
        for i, (f, module) in enumerate(rows):
            module.f, module.i = f, i
            self.model.add_module(str(i), module)
            src = self._resolve(f, i)
            self._sources.append(src)
            if isinstance(src, list):
                needed.update(src)
            elif src != i - 1:
                needed.add(src)
        self._keep = needed

    @staticmethod
    def _resolve(f: Source, i: int) -> int | list[int]:
        if isinstance(f, int):
            return i + f if f < 0 else f
        return [i + j if j < 0 else j for j in f]

    @property
    def head(self) -> Detect:
        return self.model[-1]

    def forward(self, images: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        saved: dict[int, torch.Tensor] = {}
        x = images
        for i, row in enumerate(self.model):
            src = self._sources[i]
            if isinstance(src, list):
                x = [x if j == i - 1 else saved[j] for j in src]
            elif src != i - 1:
                x = saved[src]
            x = row(x)
            if i in self._keep:
                saved[i] = x
        return x

    @torch.no_grad()
    def fuse(self) -> "YOLOv7":
        """Fold conv+BN, RepConv and the implicit layers in place; outputs stay the same (fp32 noise)."""
        for m in self.modules():
            if isinstance(m, (Conv, RepConv, Detect)):
                m.fuse()
        return self

    @property
    def is_fused(self) -> bool:
        return not any(isinstance(m, nn.BatchNorm2d) for m in self.modules())


@torch.no_grad()
def to_deploy(model: YOLOv7) -> YOLOv7:
    """The deploy form (Detect head) of a training-form model: implicit layers folded into the head,
    everything else unchanged, as the official reparameterisation notebook writes released weights."""
    if model.form == "deploy":
        return copy.deepcopy(model)
    if model.head.fused or model.is_fused:
        raise ValueError("to_deploy needs an unfused training-form model")
    head = copy.deepcopy(model.head)
    head.fuse()
    anchors = model.head.anchor_grid.reshape(3, 3, 2).float()
    deploy = build_yolov7(model.variant, model.nc, "deploy", anchors_px=anchors, names=model.names, seed=None)
    sd = {k: v for k, v in model.state_dict().items() if not re.search(r"\.(ia|im)\.", k)}
    prefix = f"model.{len(model.model) - 1}."
    sd.update({prefix + k: v for k, v in head.state_dict().items() if not k.startswith(("ia.", "im."))})
    deploy.load_state_dict(sd, strict=True)
    return deploy.to(next(model.parameters()).dtype).eval()


def default_names(nc: int) -> list[str]:
    """H2O's objects for an 8-class detector (class i = object id i + 1), else class0, class1, ..."""
    objects = list(H2O_OBJECTS[1:])
    return objects if nc == len(objects) else [f"class{i}" for i in range(nc)]


class _RowBuilder:
    """Appends cfg rows and tracks each row's output width, as the official parse_model does."""

    def __init__(self, act: type[nn.Module] | None):
        self.rows: list[tuple[Source, nn.Module]] = []
        self.widths: list[int] = []
        self.act = act

    def _width(self, f: int) -> int:
        if not self.widths:
            return 3
        return self.widths[f]  # negative = relative to the newest row, else absolute row index

    def add(self, f: Source, module: nn.Module, width: int) -> None:
        self.rows.append((f, module))
        self.widths.append(width)

    def conv(self, c2: int, k: int = 1, s: int = 1, f: int = -1) -> None:
        act = self.act() if self.act is not None else None
        self.add(f, Conv(self._width(f), c2, k, s, act), c2)

    def concat(self, f: list[int]) -> None:
        self.add(f, Concat(), sum(self.widths[j] for j in f))

    def same(self, f: int, module: nn.Module) -> None:
        """A row that keeps the width (pools, upsampling)."""
        self.add(f, module, self._width(f))

    def elan(self, c: int, hidden: int, out: int, chain: int, cat: list[int]) -> None:
        """Two 1x1s on one input, a chain of 3x3s on the second, concat, 1x1 to `out`."""
        self.conv(c, 1)
        self.conv(c, 1, f=-2)
        for _ in range(chain):
            self.conv(hidden, 3)
        self.concat(cat)
        self.conv(out, 1)


def _tiny_rows(nc: int, anchors: torch.Tensor, head_cls: type[Detect]) -> list[tuple[Source, nn.Module]]:
    r = _RowBuilder(lambda: nn.LeakyReLU(0.1))
    tiny_cat = [-1, -2, -3, -4]

    def elan(c: int) -> None:
        r.elan(c, c, 2 * c, 2, tiny_cat)

    r.conv(32, 3, 2)  # 0 P1/2
    r.conv(64, 3, 2)  # 1 P2/4
    elan(32)  # 2-7
    for c in (64, 128, 256):  # 8-14 P3, 15-21 P4, 22-28 P5
        r.same(-1, MP())
        elan(c)
    r.conv(256, 1)  # 29
    r.conv(256, 1, f=-2)  # 30
    for j, k in enumerate((5, 9, 13)):  # 31-33, each on row 30
        r.same(-1 - j, SP(k))
    r.concat(tiny_cat)  # 34
    r.conv(256, 1)  # 35
    r.concat([-1, -7])  # 36
    r.conv(256, 1)  # 37
    for c, lateral in ((128, 21), (64, 14)):  # 38-47, 48-57: top-down
        r.conv(c, 1)
        r.same(-1, nn.Upsample(scale_factor=2, mode="nearest"))
        r.conv(c, 1, f=lateral)
        r.concat([-1, -2])
        elan(c // 2)
    for c, lateral in ((128, 47), (256, 37)):  # 58-65, 66-73: bottom-up
        r.conv(c, 3, 2)
        r.concat([-1, lateral])
        elan(c // 2)
    for c, f in ((128, 57), (256, 65), (512, 73)):  # 74-76
        r.conv(c, 3, f=f)
    r.add([74, 75, 76], head_cls(nc, anchors, [128, 256, 512]), 0)  # 77
    return r.rows


def _yolov7_rows(nc: int, anchors: torch.Tensor, head_cls: type[Detect]) -> list[tuple[Source, nn.Module]]:
    r = _RowBuilder(None)  # SiLU everywhere
    backbone_cat = [-1, -3, -5, -6]
    head_cat = [-1, -2, -3, -4, -5, -6]

    def down(c: int, extra: list[int] | None = None) -> None:
        """[max-pool + 1x1] and [1x1 + 3x3/2], concatenated (plus a lateral row in the head)."""
        r.same(-1, MP())
        r.conv(c, 1)
        r.conv(c, 1, f=-3)
        r.conv(c, 3, 2)
        r.concat([-1, -3] + (extra or []))

    r.conv(32, 3, 1)  # 0
    r.conv(64, 3, 2)  # 1 P1/2
    r.conv(64, 3, 1)  # 2
    r.conv(128, 3, 2)  # 3 P2/4
    r.elan(64, 64, 256, 4, backbone_cat)  # 4-11
    down(128)  # 12-16 P3/8
    r.elan(128, 128, 512, 4, backbone_cat)  # 17-24
    down(256)  # 25-29 P4/16
    r.elan(256, 256, 1024, 4, backbone_cat)  # 30-37
    down(512)  # 38-42 P5/32
    r.elan(256, 256, 1024, 4, backbone_cat)  # 43-50
    r.add(-1, SPPCSPC(1024, 512), 512)  # 51
    for c, lateral in ((256, 37), (128, 24)):  # 52-63, 64-75: top-down
        r.conv(c, 1)
        r.same(-1, nn.Upsample(scale_factor=2, mode="nearest"))
        r.conv(c, 1, f=lateral)
        r.concat([-1, -2])
        r.elan(c, c // 2, c, 4, head_cat)
    for c, lateral in ((128, 63), (256, 51)):  # 76-88, 89-101: bottom-up
        down(c, [lateral])
        r.elan(2 * c, c, 2 * c, 4, head_cat)
    for c2, f in ((256, 75), (512, 88), (1024, 101)):  # 102-104
        r.add(f, RepConv(r.widths[f], c2), c2)
    r.add([102, 103, 104], head_cls(nc, anchors, [256, 512, 1024]), 0)  # 105
    return r.rows


def build_yolov7(variant: str = "yolov7-tiny", nc: int = 8, form: str = "deploy",
                 anchors_px: torch.Tensor | None = None, names: Sequence[str] | None = None,
                 seed: int | None = 0) -> YOLOv7:
    """Build a YOLOv7 / YOLOv7-tiny for `nc` classes in the training (IDetect) or deploy (Detect) form.

    `seed` makes the initialisation deterministic (see `init_untrained`); pass None to skip it when
    weights are loaded right after. `anchors_px` (3, 3, 2) overrides the cfg anchors.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown YOLOv7 variant {variant!r}; choose from {', '.join(VARIANTS)}")
    if form not in FORMS:
        raise ValueError(f"unknown YOLOv7 form {form!r}; choose from {', '.join(FORMS)}")
    if nc < 1:
        raise ValueError(f"nc must be >= 1, got {nc}")
    anchors = torch.tensor(DEFAULT_ANCHORS[variant], dtype=torch.float32) if anchors_px is None else anchors_px
    head_cls = IDetect if form == "training" else Detect
    rows_fn = _tiny_rows if variant == "yolov7-tiny" else _yolov7_rows
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0 if seed is None else seed)
        model = YOLOv7(rows_fn(nc, anchors, head_cls), variant, nc, form, names)
        if seed is not None:
            init_untrained(model, seed)
    return model.eval()
