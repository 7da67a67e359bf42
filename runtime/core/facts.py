"""The facts every stage agrees on, in one torch-free place.

The exporter writes these into each ONNX file's metadata and the runtime reads them back from there;
this module is the single source both sides are built from, so nothing is typed twice.
"""

from __future__ import annotations

# --- Hands -------------------------------------------------------------------------------------
HANDS: tuple[str, str] = ("left", "right")
JOINTS_PER_HAND = 21
NUM_JOINTS = 2 * JOINTS_PER_HAND  # 42: joints 0..20 left hand, 21..41 right hand
JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_1", "thumb_2", "thumb_3", "thumb_4",
    "index_1", "index_2", "index_3", "index_4",
    "middle_1", "middle_2", "middle_3", "middle_4",
    "ring_1", "ring_2", "ring_3", "ring_4",
    "little_1", "little_2", "little_3", "little_4",
)
# Bones of one hand as (parent, child) joint indices, for drawing.
HAND_BONES: tuple[tuple[int, int], ...] = tuple(
    (0 if j % 4 == 1 else j - 1, j) for j in range(1, JOINTS_PER_HAND)
)

# --- Camera ------------------------------------------------------------------------------------
# H2O cam4 intrinsics as the SHARP authors use them, at 1280x720.
H2O_INTRINSICS: dict[str, float] = {
    "fx": 636.6593017578125,
    "fy": 636.251953125,
    "cx": 635.283881879317,
    "cy": 366.8740353496978,
    "width": 1280,
    "height": 720,
}
H2O_FRAME_SIZE: tuple[int, int] = (1280, 720)  # (W, H)

# --- Masking and pose net ---------------------------------------------------------------------
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
POSE_INPUT_SIZE = 512
HEATMAP_SIZE = 128
# 1.2: how the pose graph's soft-argmax reduces a heatmap: by its row and column marginals (128-value sums)
# with a Squeeze between the two reductions, so no engine can merge them into one 16,384-term sum; uv and
# xyz then agree within fp32 noise on every engine (a file without the key may not: runtime.verify).
SOFT_ARGMAX = "marginals"
# The paper's mask threshold t = 120/255 (tuned for DPT-Hybrid): keep pixels whose depth / per-image max >= t.
# The authors compare the depth map as uint8 (0..255) with 120; training draws from {0, 120} on that scale.
DEFAULT_THRESHOLD_U8 = 120
DEFAULT_THRESHOLD = DEFAULT_THRESHOLD_U8 / 255.0
POSE_RESIZE = f"bilinear to {POSE_INPUT_SIZE}x{POSE_INPUT_SIZE} (cv2.INTER_LINEAR)"
POSE_RESAMPLE = "cv2_linear"  # 1.2: albumentations' Resize, as the authors fed their pose net

# --- Depth net (DPT-Hybrid, as the authors ran it through Hugging Face) -------------------------
DEPTH_INPUT_SIZE = 384
DEPTH_MEAN: tuple[float, float, float] = (0.5, 0.5, 0.5)
DEPTH_STD: tuple[float, float, float] = (0.5, 0.5, 0.5)
# The exact text 1.0 depth files carry (LEGACY_RESAMPLE looks it up): frozen, not derived.
DEPTH_RESIZE = "PIL BILINEAR squash to 384x384, antialiased when shrinking, horizontal pass first"

# --- Depth backends -------------------------------------------------------------------------------
# 1.1: a depth file names its backend and its resize rule as machine-readable facts ("backend",
# "resample"); a file without them is DPT-Hybrid (every 1.0 depth file is) and its rule is looked up from
# its "resize" text in LEGACY_RESAMPLE (a pose or detector file without the key, 1.0/1.1: "cv2_linear"; 1.2
# writes "resample" for them too). Resize rules: "pil_bilinear" / "pil_bicubic" are Pillow's antialiased
# BILINEAR / BICUBIC squash (runtime.core.pil_resize, bit-exact), "cv2_linear" cv2.INTER_LINEAR.
RESAMPLE_RULES: tuple[str, ...] = ("pil_bilinear", "pil_bicubic", "cv2_linear")
LEGACY_RESAMPLE: dict[str, str] = {DEPTH_RESIZE: "pil_bilinear"}  # any other 1.0 text: "cv2_linear"
DPT_HYBRID = "dpt-hybrid"
DEPTH_ANYTHING_V2_SMALL = "depth-anything-v2-small"
DEPTH_BACKENDS: tuple[str, ...] = (DPT_HYBRID, DEPTH_ANYTHING_V2_SMALL)
DEFAULT_DEPTH_BACKEND = DPT_HYBRID  # the paper's
DEPTH_RESAMPLE = "pil_bilinear"
# Depth Anything V2 Small: any square size that is a multiple of its 14-pixel patch; 518 is its own.
DEPTH_ANYTHING_INPUT_SIZE = 518
DEPTH_ANYTHING_SIZE_MULTIPLE = 14
DEPTH_ANYTHING_MEAN: tuple[float, float, float] = IMAGENET_MEAN
DEPTH_ANYTHING_STD: tuple[float, float, float] = IMAGENET_STD
DEPTH_ANYTHING_RESAMPLE = "pil_bicubic"

# --- Detector (YOLOv7) ----------------------------------------------------------------------------
DETECTOR_INPUT_SIZE = 640
LETTERBOX_PAD_VALUE = 114
DETECTOR_RESAMPLE = "cv2_linear"  # 1.2: YOLOv7's letterbox resizes with cv2.INTER_LINEAR
DETECTOR_CONF_THRESHOLD = 0.25
DETECTOR_IOU_THRESHOLD = 0.45
# Official YOLOv7 NMS bounds (utils/general.py non_max_suppression): candidates entering NMS (highest
# scores first), detections kept per image, and the per-class coordinate offset that makes one
# class-agnostic NMS class-aware (class c's boxes are moved by c x this many pixels).
DETECTOR_MAX_NMS_CANDIDATES = 30000
DETECTOR_MAX_DETECTIONS = 300
DETECTOR_CLASS_OFFSET = 4096

# --- H2O classes ------------------------------------------------------------------------------
# Object ids as in H2O's obj_pose files; 0 is "no object". The detector's class i is object id i+1.
H2O_OBJECTS: tuple[str, ...] = (
    "background", "book", "espresso", "lotion", "spray", "milk", "cocoa", "chips", "cappuccino",
)
_OBJ = H2O_OBJECTS[1:]
# Action class index = H2O action_label - 1.
H2O_ACTIONS: tuple[str, ...] = (
    *(f"grab {o}" for o in _OBJ),
    *(f"place {o}" for o in _OBJ),
    "open lotion", "open milk", "open chips", "close lotion", "close milk", "close chips",
    "pour milk", "take out espresso", "take out cocoa", "take out chips", "take out cappuccino",
    "put in espresso", "put in cocoa", "put in cappuccino", "apply lotion", "apply spray",
    "read book", "read espresso", "spray spray", "squeeze lotion",
)

# --- Frame vector (one per frame, 20 per clip) -------------------------------------------------------
CLIP_LENGTH = 20
FRAME_VECTOR_LENGTH = 135
FRAME_VECTOR_LAYOUT: dict[str, tuple[int, int]] = {
    # name: (start, stop) into the 135 numbers
    "left_hand": (0, 63),     # 21 x (u/W, v/H, z in metres), interleaved
    "right_hand": (63, 126),
    "object_box": (126, 134),  # (xmin,ymin) (xmax,ymin) (xmin,ymax) (xmax,ymax), each (x/W, y/H)
    "object_label": (134, 135),  # H2O object id as a raw number, 0 = none
}

assert len(H2O_ACTIONS) == 36 and len(H2O_OBJECTS) == 9
assert FRAME_VECTOR_LAYOUT["object_label"][1] == FRAME_VECTOR_LENGTH


def stage_facts(stage: str) -> dict:
    """The constants a runtime needs for one stage; the exporter writes exactly this into the file."""
    common = {"hands": list(HANDS), "joint_names": list(JOINT_NAMES), "num_joints": NUM_JOINTS}
    if stage == "pose":
        return {
            **common,
            "input_size": [POSE_INPUT_SIZE, POSE_INPUT_SIZE],
            "heatmap_size": HEATMAP_SIZE,
            "mean": list(IMAGENET_MEAN),
            "std": list(IMAGENET_STD),
            "normalisation": "in graph: (x - mean) / std on RGB in [0,1]",
            "resize": POSE_RESIZE,
            "default_threshold": DEFAULT_THRESHOLD,
            "z_unit": "mm",
            "resample": POSE_RESAMPLE,  # 1.2
            "soft_argmax": SOFT_ARGMAX,  # 1.2
        }
    if stage == "action":
        return {
            "clip_length": CLIP_LENGTH,
            "frame_vector_length": FRAME_VECTOR_LENGTH,
            "frame_vector_layout": {k: list(v) for k, v in FRAME_VECTOR_LAYOUT.items()},
            "frame_vector_z_unit": "m",
            "action_names": list(H2O_ACTIONS),
            "object_names": list(H2O_OBJECTS),
        }
    if stage == "depth":
        return depth_facts(DEFAULT_DEPTH_BACKEND)
    if stage == "detector":
        return {
            "input_size": [DETECTOR_INPUT_SIZE, DETECTOR_INPUT_SIZE],
            "letterbox_pad_value": LETTERBOX_PAD_VALUE,
            "normalisation": "RGB / 255, no mean/std",
            "conf_threshold": DETECTOR_CONF_THRESHOLD,
            "iou_threshold": DETECTOR_IOU_THRESHOLD,
            "object_names": list(H2O_OBJECTS),
            "class_to_object_id": "object id = class index + 1",
            "resample": DETECTOR_RESAMPLE,  # 1.2
        }
    if stage == "frame":
        return {"depth": stage_facts("depth"), "pose": stage_facts("pose")}
    raise KeyError(f"unknown stage {stage!r}")


def depth_facts(backend: str, size: int | None = None) -> dict:
    """The depth stage's facts for one backend at one square input size (its default when None)."""
    if backend == DPT_HYBRID:
        if size not in (None, DEPTH_INPUT_SIZE):
            raise ValueError(f"DPT-Hybrid takes {DEPTH_INPUT_SIZE}x{DEPTH_INPUT_SIZE} only, not {size}")
        return {
            "input_size": [DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE],
            "mean": list(DEPTH_MEAN),
            "std": list(DEPTH_STD),
            "normalisation": "in graph: (x - 0.5) / 0.5 on RGB in [0,1]",
            "resize": DEPTH_RESIZE,
            "default_threshold": DEFAULT_THRESHOLD,
            "backend": DPT_HYBRID,  # 1.1
            "resample": DEPTH_RESAMPLE,  # 1.1
        }
    if backend == DEPTH_ANYTHING_V2_SMALL:
        n = DEPTH_ANYTHING_INPUT_SIZE if size is None else int(size)
        if n < DEPTH_ANYTHING_SIZE_MULTIPLE or n % DEPTH_ANYTHING_SIZE_MULTIPLE:
            raise ValueError(f"{DEPTH_ANYTHING_V2_SMALL} takes a positive multiple of {DEPTH_ANYTHING_SIZE_MULTIPLE} "
                             f"(e.g. 252, 364, {DEPTH_ANYTHING_INPUT_SIZE}), not {n}")
        return {
            "input_size": [n, n],
            "mean": list(DEPTH_ANYTHING_MEAN),
            "std": list(DEPTH_ANYTHING_STD),
            "normalisation": "in graph: (x - mean) / std on RGB in [0,1]",
            "resize": f"Pillow BICUBIC squash to {n}x{n}, antialiased when shrinking, horizontal pass first",
            "default_threshold": DEFAULT_THRESHOLD,
            "backend": DEPTH_ANYTHING_V2_SMALL,
            "resample": DEPTH_ANYTHING_RESAMPLE,
            "size_multiple": DEPTH_ANYTHING_SIZE_MULTIPLE,
        }
    raise ValueError(f"unknown depth backend {backend!r}; choose from {', '.join(DEPTH_BACKENDS)}")
