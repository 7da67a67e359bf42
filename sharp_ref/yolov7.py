"""YOLOv7 and YOLOv7-tiny, the detector SHARP takes the manipulated object's box and label from.

Written from the published architecture (WongKinYiu/yolov7 `cfg/{training,deploy}/yolov7{,-tiny}.yaml`)
so that official checkpoints load key for key: `model.<row>.…` with one child of an `nn.Sequential` per
cfg row. Two forms per variant: *training* (IDetect head with implicit layers, `ia.*`/`im.*`) and
*deploy* (Detect head, the released-weights form). `fuse()` folds conv+BN, RepConv branches and the
implicit layers the way the official `Model.fuse()` does, so a fused state dict loads too.

In eval mode `forward` returns the official inference output: decoded pre-NMS predictions
(B, N, 5 + nc) = (cx, cy, w, h in input pixels, objectness, class scores), rows P3, P4, P5 and within
a level (anchor, y, x). In train mode it returns the raw levels (B, 3, ny, nx, 5 + nc) for a loss.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import H2O_OBJECTS

VARIANTS: tuple[str, ...] = ("yolov7", "yolov7-tiny")
FORMS: tuple[str, ...] = ("training", "deploy")
HEAD_ROW: dict[str, int] = {"yolov7-tiny": 77, "yolov7": 105}
STRIDES: tuple[int, int, int] = (8, 16, 32)
NUM_ANCHORS = 3
BN_EPS = 1e-3  # official initialize_weights sets this on every BatchNorm2d
BN_MOMENTUM = 0.03
# Default anchors in pixels, (w, h) per anchor, levels P3/P4/P5. A checkpoint's buffers override these.
DEFAULT_ANCHORS: dict[str, tuple[tuple[tuple[int, int], ...], ...]] = {
    "yolov7-tiny": (((10, 13), (16, 30), (33, 23)), ((30, 61), (62, 45), (59, 119)),
                    ((116, 90), (156, 198), (373, 326))),
    "yolov7": (((12, 16), (19, 36), (40, 28)), ((36, 75), (76, 55), (72, 146)),
               ((142, 110), (192, 243), (459, 401))),
}

Source = int | list[int]  # a cfg row's `from`: -1 (previous row), a row index, or a list of them


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=BN_EPS, momentum=BN_MOMENTUM)


@torch.no_grad()
def _fold_bn(weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight/bias with a following eval-mode BatchNorm folded in."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = weight * scale.reshape(-1, 1, 1, 1)
    b = bn.bias - bn.running_mean * scale
    if bias is not None:
        b = b + bias * scale
    return w, b


class Conv(nn.Module):
    """Bias-free conv (pad k//2) -> BN -> activation; after `fuse()` a biased conv -> activation."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, act: nn.Module | None = None):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, bias=False)
        self.bn: nn.BatchNorm2d | None = _bn(c2)
        self.act = act if act is not None else nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return self.act(x)

    @torch.no_grad()
    def fuse(self) -> None:
        if self.bn is None:
            return
        w, b = _fold_bn(self.conv.weight, self.conv.bias, self.bn)
        fused = nn.Conv2d(self.conv.in_channels, self.conv.out_channels, self.conv.kernel_size,
                          self.conv.stride, self.conv.padding, bias=True).to(w.dtype)
        fused.weight.copy_(w)
        fused.bias.copy_(b)
        self.conv = fused
        self.bn = None


class Concat(nn.Module):
    """Channel concatenation in `from` order."""

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(xs, 1)


class MP(nn.Module):
    """2x2 stride-2 max-pool (down-sampling)."""

    def __init__(self):
        super().__init__()
        self.m = nn.MaxPool2d(kernel_size=2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class SP(nn.Module):
    """k x k stride-1 max-pool that keeps the size (tiny's SPP)."""

    def __init__(self, k: int):
        super().__init__()
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class SPPCSPC(nn.Module):
    """yolov7's spatial pyramid pooling in a CSP block (row 51)."""

    def __init__(self, c1: int, c2: int, pools: Sequence[int] = (5, 9, 13)):
        super().__init__()
        c_ = c2  # hidden width = 2 * c2 * 0.5 in the official code
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c1, c_, 1)
        self.cv3 = Conv(c_, c_, 3)
        self.cv4 = Conv(c_, c_, 1)
        self.m = nn.ModuleList(nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2) for k in pools)
        self.cv5 = Conv(4 * c_, c_, 1)
        self.cv6 = Conv(c_, c_, 3)
        self.cv7 = Conv(2 * c_, c2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.cv4(self.cv3(self.cv1(x)))
        y1 = self.cv6(self.cv5(torch.cat([x1] + [pool(x1) for pool in self.m], 1)))
        return self.cv7(torch.cat((y1, self.cv2(x)), 1))


class RepConv(nn.Module):
    """act(3x3 conv+BN + 1x1 conv+BN); `fuse()` sums both into one 3x3 `rbr_reparam`.

    The identity branch of RepVGG needs c_in == c_out, which no yolov7 row has, so it is not built.
    """

    def __init__(self, c1: int, c2: int, k: int = 3, s: int = 1):
        super().__init__()
        if c1 == c2 and s == 1:
            raise ValueError("RepConv with an identity branch (c1 == c2, stride 1) is not part of yolov7")
        self.act = nn.SiLU()
        self.rbr_dense: nn.Sequential | None = nn.Sequential(nn.Conv2d(c1, c2, k, s, k // 2, bias=False), _bn(c2))
        self.rbr_1x1: nn.Sequential | None = nn.Sequential(nn.Conv2d(c1, c2, 1, s, 0, bias=False), _bn(c2))
        self.rbr_reparam: nn.Conv2d | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.rbr_reparam is not None:
            return self.act(self.rbr_reparam(x))
        return self.act(self.rbr_dense(x) + self.rbr_1x1(x))

    @torch.no_grad()
    def fuse(self) -> None:
        if self.rbr_reparam is not None:
            return
        dense, one = self.rbr_dense[0], self.rbr_1x1[0]
        w3, b3 = _fold_bn(dense.weight, None, self.rbr_dense[1])
        w1, b1 = _fold_bn(one.weight, None, self.rbr_1x1[1])
        pad = (dense.kernel_size[0] - 1) // 2
        w = w3 + F.pad(w1, [pad, pad, pad, pad])
        fused = nn.Conv2d(dense.in_channels, dense.out_channels, dense.kernel_size, dense.stride,
                          dense.padding, bias=True).to(w.dtype)
        fused.weight.copy_(w)
        fused.bias.copy_(b3 + b1)
        self.rbr_reparam = fused
        self.rbr_dense = None
        self.rbr_1x1 = None


class ImplicitA(nn.Module):
    """Learned additive per-channel offset (YOLOR implicit knowledge)."""

    def __init__(self, c: int):
        super().__init__()
        self.implicit = nn.Parameter(torch.zeros(1, c, 1, 1))
        nn.init.normal_(self.implicit, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.implicit + x


class ImplicitM(nn.Module):
    """Learned multiplicative per-channel scale (YOLOR implicit knowledge)."""

    def __init__(self, c: int):
        super().__init__()
        self.implicit = nn.Parameter(torch.ones(1, c, 1, 1))
        nn.init.normal_(self.implicit, mean=1.0, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.implicit * x


def decode_level(raw: torch.Tensor, anchor_grid: torch.Tensor, stride: int) -> torch.Tensor:
    """Raw head output (B, na, ny, nx, no) -> (B, na*ny*nx, no) boxes in input pixels, sigmoid scores.

    Same arithmetic as the official eval branch, written without in-place writes so it traces cleanly.
    """
    _, na, ny, nx, _ = raw.shape
    y = raw.sigmoid()
    gy, gx = torch.meshgrid(torch.arange(ny, device=raw.device), torch.arange(nx, device=raw.device),
                            indexing="ij")
    grid = torch.stack((gx, gy), 2).view(1, 1, ny, nx, 2).to(raw.dtype)
    xy = (y[..., 0:2] * 2.0 - 0.5 + grid) * stride
    wh = (y[..., 2:4] * 2) ** 2 * anchor_grid.view(1, na, 1, 1, 2)
    return torch.cat((xy, wh, y[..., 4:]), -1).flatten(1, 3)


class Detect(nn.Module):
    """Deploy head: one 1x1 conv per level; buffers `anchors` (grid units) and `anchor_grid` (pixels)."""

    def __init__(self, nc: int, anchors_px: torch.Tensor, ch: Sequence[int]):
        super().__init__()
        self.nc = nc
        self.no = nc + 5
        self.nl = len(ch)
        self.na = NUM_ANCHORS
        self.stride = STRIDES
        a = anchors_px.float().view(self.nl, self.na, 2)
        self.register_buffer("anchors", a / torch.tensor(STRIDES, dtype=torch.float32).view(-1, 1, 1))
        self.register_buffer("anchor_grid", a.clone().view(self.nl, 1, self.na, 1, 1, 2))
        self.m = nn.ModuleList(nn.Conv2d(c, self.no * self.na, 1) for c in ch)

    def level(self, i: int, x: torch.Tensor) -> torch.Tensor:
        return self.m[i](x)

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
        raw = []
        for i, x in enumerate(xs):
            x = self.level(i, x)
            raw.append(x.unflatten(1, (self.na, self.no)).permute(0, 1, 3, 4, 2).contiguous())
        if self.training:
            return raw
        return torch.cat([decode_level(r, self.anchor_grid[i], self.stride[i]) for i, r in enumerate(raw)], 1)

    @torch.no_grad()
    def add_bias_priors(self) -> None:
        """The official fresh-model priors: few objects per cell, classes near uniform."""
        for conv, s in zip(self.m, self.stride):
            b = conv.bias.view(self.na, -1)
            b[:, 4] += math.log(8 / (640 / s) ** 2)
            b[:, 5:] += math.log(0.6 / (self.nc - 0.99)) if self.nc > 1 else 0.0

    def fuse(self) -> None:
        """Nothing to fold in the deploy head."""


class IDetect(Detect):
    """Training head: x + ia -> 1x1 conv -> times im. After `fuse()` the implicits live in the conv.

    As in the official code the fused module still holds `ia.*`/`im.*` (so a fused state dict has
    them) but never applies them again.
    """

    def __init__(self, nc: int, anchors_px: torch.Tensor, ch: Sequence[int]):
        super().__init__(nc, anchors_px, ch)
        self.ia = nn.ModuleList(ImplicitA(c) for c in ch)
        self.im = nn.ModuleList(ImplicitM(self.no * self.na) for _ in ch)
        self.fused = False

    def level(self, i: int, x: torch.Tensor) -> torch.Tensor:
        if self.fused:
            return self.m[i](x)
        return self.im[i](self.m[i](self.ia[i](x)))

    @torch.no_grad()
    def fuse(self) -> None:
        """W' = m * W, b' = m * (b + W a): the deploy weights the training weights stand for."""
        if self.fused:
            return
        for conv, a, m in zip(self.m, self.ia, self.im):
            w = conv.weight
            conv.bias.add_((w.flatten(1) @ a.implicit.flatten()).to(conv.bias.dtype))
            scale = m.implicit.flatten()
            conv.bias.mul_(scale)
            w.mul_(scale.view(-1, 1, 1, 1))
        self.fused = True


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


def calibration_images(size: int, seed: int = 0) -> torch.Tensor:
    """A small seeded batch spanning what a detector sees: pixel noise, smooth blobs, flat grey (the
    letterbox pad) and a hard-edged two-tone frame."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, size, size, generator=g)
    smooth = torch.zeros(1, 3, size, size)
    for cell in (8, 32, 128):
        n = max(size // cell, 1)
        smooth += F.interpolate(torch.rand(1, 3, n, n, generator=g), size=(size, size), mode="bilinear",
                                align_corners=False)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    grey = torch.full((1, 3, size, size), 114 / 255)
    edges = torch.zeros(1, 3, size, size)
    edges[..., : size // 3, :] = 1.0
    edges[..., :, size // 2 :] = 0.6
    return torch.cat((noise, smooth, grey, edges))


@torch.no_grad()
def init_untrained(model: YOLOv7, seed: int = 0, logit_std: float = 2.0, gain: float = 1.0,
                   calibration_size: int = 192) -> None:
    """Deterministic weights whose outputs depend on the image without amplifying rounding noise.

    Random nets whose BN statistics are fitted per channel are chaotic (dividing by small fitted
    variances): a new image moves the logits far and fp32 noise becomes pixels. So each conv feeding
    a BN gets normal weights scaled to keep the variance through conv+act (times `gain`: below 1 the
    signal fades under the biases and the output ignores the image); each BN subtracts the
    per-channel mean it sees on `calibration_images` (else the DC part drowns the image) but gets a
    random variance in [0.5, 2] and scale in [0.8, 1.2] (folding them is still exercised); the head
    convs are rescaled so raw logits have std `logit_std`; the official bias priors go on top.
    """
    g = torch.Generator().manual_seed(seed)

    def uniform(n: int, lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=g)

    # E[act(x)^2] for x ~ N(0, 1): what keeps a conv+BN+act layer's output variance at its input's.
    second_moment = 0.5046 if model.variant == "yolov7-tiny" else 0.3555  # LeakyReLU(0.1) / SiLU

    def scaled_normal(conv: nn.Conv2d, scale: float) -> None:
        fan_in = conv.weight[0].numel()
        conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * (scale / math.sqrt(fan_in * second_moment)))

    def centre(bn: nn.BatchNorm2d, inputs: tuple[torch.Tensor]) -> None:
        n = bn.num_features
        bn.running_mean.copy_(inputs[0].mean((0, 2, 3)))
        bn.running_var.copy_(uniform(n, 0.5, 2.0))
        bn.weight.copy_(torch.sqrt(bn.running_var + bn.eps) * uniform(n, 0.8, 1.2))
        bn.bias.copy_(0.05 * torch.randn(n, generator=g))

    bns = []
    for m in model.modules():
        if isinstance(m, Conv):
            scaled_normal(m.conv, gain)
            bns.append(m.bn)
        elif isinstance(m, RepConv):
            for branch in (m.rbr_dense, m.rbr_1x1):
                scaled_normal(branch[0], gain / math.sqrt(2.0))
                bns.append(branch[1])
    head = model.head
    for conv in head.m:
        nn.init.zeros_(conv.bias)
    raw: list[torch.Tensor] = []
    hooks = [bn.register_forward_pre_hook(centre) for bn in bns]  # fitted just before first use,
    hooks += [conv.register_forward_hook(lambda _m, _i, out: raw.append(out)) for conv in head.m]  # so one pass
    model.eval()
    model(calibration_images(calibration_size, seed))
    for h in hooks:
        h.remove()
    for conv, out in zip(head.m, raw):
        conv.weight.mul_(logit_std / out.std().clamp_min(1e-6))
    head.add_bias_priors()
