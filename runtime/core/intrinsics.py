"""Pinhole camera intrinsics: the one `cam.json` format, checked on the way in and written atomically.

3D hand joints are lifted from pixels with these numbers, so a wrong or mis-scaled camera silently
corrupts every depth; that is why every way in (JSON, H2O text, direct construction) is validated.

Pixel convention is OpenCV's: integer coordinates are pixel centres, so the image spans
[-0.5, width - 0.5]. Resizing a frame by s maps a point x to (x + 0.5) * s - 0.5 (what cv2.resize does),
and `scaled_to` moves the principal point the same way.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.core.atomic import atomic_write_text

REQUIRED_KEYS: tuple[str, ...] = ("fx", "fy", "cx", "cy", "width", "height")
OPTIONAL_KEYS: tuple[str, ...] = ("skew", "dist")
# OpenCV distortion vectors: (k1 k2 p1 p2), + k3, + k4 k5 k6, + s1..s4, + tauX tauY.
DIST_LENGTHS: tuple[int, ...] = (4, 5, 8, 12, 14)
# Relative difference of the x and y scale factors above which a resize is called an aspect change.
ASPECT_TOLERANCE = 1e-3
H2O_FIELDS: tuple[str, ...] = REQUIRED_KEYS  # cam_intrinsics.txt: "fx fy cx cy width height"
# Physically sane ranges. A focal length (in pixels) between 0.05 and 100 times the frame's larger side
# is a field of view across that side between about 170 and 0.6 degrees; outside it the pinhole model
# means nothing (or float32 overflows: fx = 1e300 lifted every joint to 0). Skew at most the focal
# length (pixel axes at least 45 degrees apart), distortion coefficients at most 1000 in magnitude,
# frame sides at most 65536 pixels.
FOCAL_RATIO_RANGE: tuple[float, float] = (0.05, 100.0)
MAX_SKEW_RATIO = 1.0
MAX_DIST_COEFF = 1000.0
MAX_SIDE_PX = 65536


class IntrinsicsError(ValueError):
    """A camera file or value a user supplied is unusable; the message names the source and the problem."""

    def __init__(self, problem: str, source: str | os.PathLike | None = None):
        self.problem = problem
        self.source = None if source is None else str(source)
        super().__init__(problem if source is None else f"{source}: {problem}")


def _number(name: str, value: Any) -> float:
    """A finite real number, not a bool or a string that happens to parse."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise IntrinsicsError(f"{name} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise IntrinsicsError(f"{name} must be finite, got {value!r}")
    return out


def _size(name: str, value: Any) -> int:
    """A positive whole number of pixels (1280 and 1280.0 both accepted)."""
    out = _number(name, value)
    if not out.is_integer() or out <= 0:
        raise IntrinsicsError(f"{name} must be a positive whole number of pixels, got {value!r}")
    return int(out)


def _dist(value: Any) -> tuple[float, ...] | None:
    if value is None:
        return None
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise IntrinsicsError(f"dist must be a list of numbers, got {value!r}")
    coeffs = list(value.reshape(-1)) if isinstance(value, np.ndarray) else list(value)
    if len(coeffs) not in DIST_LENGTHS:
        raise IntrinsicsError(
            f"dist must have {', '.join(map(str, DIST_LENGTHS))} coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]), "
            f"got {len(coeffs)}"
        )
    return tuple(_number(f"dist[{i}]", c) for i, c in enumerate(coeffs))


@dataclass(frozen=True)
class Intrinsics:
    """fx, fy, cx, cy in pixels of a width x height frame; optional skew and OpenCV distortion coefficients.

    Construction validates, so an Intrinsics object in hand is always usable.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    skew: float = 0.0
    dist: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "skew"):
            object.__setattr__(self, name, _number(name, getattr(self, name)))
        for name in ("width", "height"):
            object.__setattr__(self, name, _size(name, getattr(self, name)))
        object.__setattr__(self, "dist", _dist(self.dist))
        self.validate()

    # --- checks ---------------------------------------------------------------------------------
    def validate(self, source: str | os.PathLike | None = None) -> "Intrinsics":
        """Raise IntrinsicsError for a camera no lens could have; return self so calls chain."""
        try:
            for name in ("width", "height"):
                if getattr(self, name) > MAX_SIDE_PX:
                    raise IntrinsicsError(f"{name} must be at most {MAX_SIDE_PX} pixels, got {getattr(self, name)}")
            side = max(self.width, self.height)
            low, high = FOCAL_RATIO_RANGE[0] * side, FOCAL_RATIO_RANGE[1] * side
            for name in ("fx", "fy"):
                value = getattr(self, name)
                if value <= 0:
                    raise IntrinsicsError(f"{name} must be positive, got {value!r}")
                if not low <= value <= high:
                    raise IntrinsicsError(
                        f"{name}={value!r} px is outside the sane range {low:g}..{high:g} px for a "
                        f"{self.width}x{self.height} frame ({FOCAL_RATIO_RANGE[0]:g} to {FOCAL_RATIO_RANGE[1]:g} "
                        "times the larger side); is it in pixels of this resolution?"
                    )
            if abs(self.skew) > MAX_SKEW_RATIO * max(self.fx, self.fy):
                raise IntrinsicsError(f"skew={self.skew!r} is larger than the focal length; real lenses have "
                                      "skew near 0")
            if self.dist is not None and any(abs(c) > MAX_DIST_COEFF for c in self.dist):
                raise IntrinsicsError(f"distortion coefficients must be at most {MAX_DIST_COEFF:g} in magnitude, "
                                      f"got {list(self.dist)}")
            if not 0.0 <= self.cx <= self.width:
                raise IntrinsicsError(
                    f"principal point cx={self.cx!r} is outside the frame (0..{self.width}); "
                    "is the file for another resolution?"
                )
            if not 0.0 <= self.cy <= self.height:
                raise IntrinsicsError(
                    f"principal point cy={self.cy!r} is outside the frame (0..{self.height}); "
                    "is the file for another resolution?"
                )
        except IntrinsicsError as err:
            if source is None:
                raise
            raise IntrinsicsError(err.problem, source) from None
        return self

    # --- conversions --------------------------------------------------------------------------------
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64) that OpenCV's functions take."""
        return np.array(
            [[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def dist_coeffs(self) -> np.ndarray:
        """Distortion vector for OpenCV (zeros(5) when the camera has none)."""
        return np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=np.float64)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), the order OpenCV uses for image sizes."""
        return (self.width, self.height)

    def to_dict(self) -> dict[str, Any]:
        """The canonical cam.json content: required keys always, skew and dist only when they say something."""
        out: dict[str, Any] = {k: getattr(self, k) for k in REQUIRED_KEYS}
        if self.skew != 0.0:
            out["skew"] = self.skew
        if self.dist is not None:
            out["dist"] = list(self.dist)
        return out

    @classmethod
    def from_dict(cls, data: Any, source: str | os.PathLike | None = None) -> "Intrinsics":
        """Build from parsed JSON; unknown or missing keys are errors so a typo cannot pass silently."""
        try:
            if not isinstance(data, dict):
                raise IntrinsicsError(f"expected a JSON object with keys {', '.join(REQUIRED_KEYS)}, "
                                      f"got {type(data).__name__}")
            missing = [k for k in REQUIRED_KEYS if k not in data]
            if missing:
                raise IntrinsicsError(f"missing key(s) {', '.join(missing)}")
            allowed = REQUIRED_KEYS + OPTIONAL_KEYS
            extra = sorted(k for k in data if k not in allowed)
            if extra:
                raise IntrinsicsError(f"unknown key(s) {', '.join(map(repr, extra))}; allowed: {', '.join(allowed)}")
            return cls(**{k: data[k] for k in allowed if k in data})
        except IntrinsicsError as err:
            if source is None:
                raise
            raise IntrinsicsError(err.problem, source) from None

    # --- files --------------------------------------------------------------------------------------
    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "Intrinsics":
        """Read and validate a cam.json."""
        text = _read_text(path)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            where = f"line {err.lineno} column {err.colno}"
            raise IntrinsicsError(f"not valid JSON ({err.msg} at {where})", path) from None
        return cls.from_dict(data, source=path)

    @classmethod
    def from_h2o_txt(cls, path: str | os.PathLike) -> "Intrinsics":
        """Read H2O's cam_intrinsics.txt: six whitespace-separated numbers `fx fy cx cy width height`."""
        words = _read_text(path).split()
        if len(words) != len(H2O_FIELDS):
            raise IntrinsicsError(
                f"expected {len(H2O_FIELDS)} numbers ({' '.join(H2O_FIELDS)}), found {len(words)}", path
            )
        values: dict[str, float] = {}
        for name, word in zip(H2O_FIELDS, words):
            try:
                values[name] = float(word)
            except ValueError:
                raise IntrinsicsError(f"{name} is not a number: {word!r}", path) from None
        return cls.from_dict(values, source=path)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "Intrinsics":
        """A camera file either way: H2O's cam_intrinsics.txt (a `.txt` name) or a cam.json (anything else)."""
        return cls.from_h2o_txt(path) if Path(path).suffix.lower() == ".txt" else cls.from_json(path)

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write cam.json atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        if path.is_dir():
            raise IntrinsicsError("is a folder; give the output a file name such as cam.json", path)
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        return atomic_write_text(path, text)

    # --- resolution -------------------------------------------------------------------------------
    def scaled_to(self, width: int, height: int, force: bool = False) -> "Intrinsics":
        """The same camera for frames resized to width x height.

        A change of aspect ratio usually means the video was cropped, not resized, and scaling would
        then be wrong; it is refused unless force=True, which scales each axis on its own.
        """
        width, height = _size("width", width), _size("height", height)
        if (width, height) == self.size:
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > ASPECT_TOLERANCE * max(sx, sy) and not force:
            raise IntrinsicsError(
                f"frame size {width}x{height} has a different aspect ratio from the calibrated "
                f"{self.width}x{self.height} (scale {sx:.4f} vs {sy:.4f}); the video may be cropped. "
                "Calibrate at this resolution, or force per-axis scaling"
            )
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
            skew=self.skew * sx,
            dist=self.dist,  # coefficients act on normalised coordinates: unchanged by a resize
        )


def _read_text(path: str | os.PathLike) -> str:
    """A camera file's text: a regular file of at most CAMERA_FILE_CAP bytes, UTF-8."""
    from runtime.core.validate import CAMERA_FILE_CAP, InputFileError, read_text_capped

    try:
        return read_text_capped(path, CAMERA_FILE_CAP, "camera file")
    except InputFileError as err:
        problem = "file not found" if err.problem == "no such file" else err.problem
        raise IntrinsicsError(problem, path) from None
