"""The paper's metrics for a trained model, through torch or through the exported ONNX graph.

Pose: MPJPE (mm) for left, right and both hands over the frames where a hand is annotated and predicted
present (the authors' test code), plus the same over annotated hands only and handedness accuracy.
Torch follows the authors' data path (mask the 1280x720 frame with the resized uint8 map, squash to
512); ONNX feeds pose.onnx as the runtime does (frame squashed to 512, depth map and threshold into the
graph, which masks at 512), so the two differ only on mask-boundary pixels.
Action: top-1 accuracy, or for the hidden test split the challenge file `action_labels.json`
({"modality": "hand+obj", "<clip id>": action_label}), as the authors' test_h2o writes it.

The ONNX functions need numpy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.core import stage_inputs
from runtime.core.contract import facts_from_metadata
from runtime.core.facts import CLIP_LENGTH, DEFAULT_THRESHOLD_U8, JOINTS_PER_HAND, POSE_INPUT_SIZE
from runtime.core.frame_vector import sample_indices
from runtime.core.metrics import HandErrorAccumulator, handedness_present, top1_accuracy
from runtime.h2o import SUBMISSION_MODALITY, SUBMISSION_NAME, write_submission  # noqa: F401 (the format, torch-free)
from sharp_ref import h2o
from sharp_ref.training import TrainingError, progress


# --- shared ----------------------------------------------------------------------------------------
def pose_ground_truth(root: Path, frame: h2o.PoseFrame) -> tuple[np.ndarray, np.ndarray, h2o.Intrinsics]:
    """(xyz (42,3) mm with unannotated hands zeroed, present (2,), camera) of one frame."""
    xyz_m, present = h2o.read_hand_pose(root / frame.sibling(h2o.HAND_POSE_DIR, ".txt"))
    xyz = xyz_m * 1000.0
    xyz[np.repeat(~present, JOINTS_PER_HAND)] = 0.0
    return xyz, present, h2o.sequence_intrinsics(root / frame.cam_dir)


def write_pose_files(out_root: Path, frame: h2o.PoseFrame, uv: np.ndarray, z: np.ndarray) -> None:
    """The authors' own-pose cache: 42 x (u px, v px, z mm), unzeroed, in cam4/hand_pose_3d_own/."""
    path = out_root / frame.sibling(h2o.PRED_POSE_DIR, ".txt")
    path.parent.mkdir(parents=True, exist_ok=True)
    values = np.concatenate([uv, z[:, None]], axis=1).reshape(-1)
    path.write_text(" ".join(f"{v:.6f}" for v in values) + "\n")


def pose_summary(paper: HandErrorAccumulator, annotated: HandErrorAccumulator, correct: int, n: int,
                 backend: str) -> dict:
    return {"backend": backend, "frames": n, "mpjpe_mm": paper.result(), "mpjpe_annotated_mm": annotated.result(),
            "handedness_accuracy": correct / max(1, 2 * n)}


# --- pose through torch ----------------------------------------------------------------------------
def load_pose_model(weights: Path, input_size: int = POSE_INPUT_SIZE, trunk: str = "efficientnet_v2_s"):
    from sharp_ref.checkpoints import load_into, read_state_dict
    from sharp_ref.effhandegonet3d import build_effhandegonet3d
    from sharp_ref.training.train_pose import build_pose_model

    if input_size == POSE_INPUT_SIZE and trunk == "efficientnet_v2_s":
        return build_effhandegonet3d(weights)[0]
    model = build_pose_model(input_size, trunk=trunk)
    load_into(model, read_state_dict(weights), str(weights))
    return model.eval()


def evaluate_pose_torch(root: Path, frames: list[h2o.PoseFrame], weights: Path, input_size: int = POSE_INPUT_SIZE,
                        trunk: str = "efficientnet_v2_s", threshold: int = DEFAULT_THRESHOLD_U8, mask: bool = True,
                        batch_size: int = 8, device: str = "auto", write_poses: Path | None = None,
                        show_progress: bool = True, model=None) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from sharp_ref.training import pick_device
    from sharp_ref.training.datasets import PoseFrames
    from sharp_ref.training.train_pose import forward_eval

    dev = pick_device(device)
    model = (model if model is not None else load_pose_model(weights, input_size, trunk)).to(dev).eval()
    data = PoseFrames(root, frames, train=False, input_size=input_size, mask=mask, thresholds=(threshold,))
    paper, annotated, correct, n = HandErrorAccumulator(), HandErrorAccumulator(), 0, 0
    bar = progress(len(data), show_progress)
    with torch.no_grad():
        for batch in DataLoader(data, batch_size, shuffle=False):
            out = forward_eval(model, batch, dev)
            logits = torch.stack([out["left"], out["right"]], 1).cpu().numpy()
            pred_present = handedness_present(logits)
            xyz, gt = out["xyz"].cpu().numpy(), batch["xyz"].numpy()
            gt_present = batch["present"].numpy().astype(bool)
            paper.update(xyz, gt, gt_present, pred_present)
            annotated.update(xyz, gt, gt_present)
            correct += int((pred_present == gt_present).sum())
            if write_poses is not None:
                uv, z = out["uv"].cpu().numpy(), out["z"].cpu().numpy()
                for k, idx in enumerate(batch["index"].tolist()):
                    write_pose_files(write_poses, frames[idx], uv[k], z[k])
            n += len(gt)
            bar.update(n)
    bar.close()
    return pose_summary(paper, annotated, correct, n, "torch")


# --- pose through onnxruntime ----------------------------------------------------------------------
def onnx_session(path: Path):
    from runtime.core.ort_session import ort_session

    if not Path(path).is_file():
        raise TrainingError(f"{path}: no such ONNX file")
    try:
        return ort_session(path)
    except Exception as e:  # onnxruntime raises its own types for unreadable graphs
        raise TrainingError(f"{path}: onnxruntime cannot load it ({str(e).splitlines()[0]})") from None


def static_size(session, name: str, axis: int, default: int) -> int:
    for inp in session.get_inputs():
        if inp.name == name and isinstance(inp.shape[axis], int):
            return int(inp.shape[axis])
    return default


def evaluate_pose_onnx(root: Path, frames: list[h2o.PoseFrame], onnx_path: Path, threshold: int = DEFAULT_THRESHOLD_U8,
                       mask: bool = True, batch_size: int = 4, write_poses: Path | None = None,
                       show_progress: bool = True) -> dict:
    """pose.onnx on each frame: image (B,3,S,S) RGB [0,1], depth (B,1,384,384) = cached uint8 / 255, K, size."""
    session = onnx_session(onnx_path)
    names = {i.name for i in session.get_inputs()}
    expected = {"image", "depth", "K", "image_size", "threshold"}
    if names != expected:
        raise TrainingError(f"{onnx_path}: inputs {sorted(names)} are not the pose stage's {sorted(expected)}")
    size = static_size(session, "image", 2, POSE_INPUT_SIZE)
    facts = {**facts_from_metadata(session.get_modelmeta().custom_metadata_map), "input_size": [size, size]}
    t = np.array([threshold / 255.0 if mask else 0.0], np.float32)
    paper, annotated, correct, n = HandErrorAccumulator(), HandErrorAccumulator(), 0, 0
    bar = progress(len(frames), show_progress)
    for start in range(0, len(frames), batch_size):
        chunk = frames[start:start + batch_size]
        images, depths, Ks, sizes, gts, presents = [], [], [], [], [], []
        for frame in chunk:
            rgb = h2o.read_rgb(root / frame.rgb)
            h, w = rgb.shape[:2]
            images.append(stage_inputs.pose_image(rgb, facts)[0])
            if mask:
                depths.append(h2o.read_depth_cache(root / frame.sibling(h2o.DEPTH_CACHE_DIR, ".png"))[None] / 255.0)
            else:
                depths.append(np.ones((1, 384, 384)))
            xyz, present, cam = pose_ground_truth(root, frame)
            Ks.append(cam.matrix())
            sizes.append([w, h])
            gts.append(xyz)
            presents.append(present)
        feeds = {"image": np.asarray(images, np.float32), "depth": np.asarray(depths, np.float32),
                 "K": np.asarray(Ks, np.float32), "image_size": np.asarray(sizes, np.float32), "threshold": t}
        outputs = dict(zip([o.name for o in session.get_outputs()], session.run(None, feeds)))
        pred_present = handedness_present(outputs["handedness"])
        gt, gt_present = np.asarray(gts), np.asarray(presents)
        paper.update(outputs["xyz"], gt, gt_present, pred_present)
        annotated.update(outputs["xyz"], gt, gt_present)
        correct += int((pred_present == gt_present).sum())
        if write_poses is not None:
            for k, frame in enumerate(chunk):
                write_pose_files(write_poses, frame, outputs["uv"][k], outputs["z"][k])
        n += len(chunk)
        bar.update(n)
    bar.close()
    return pose_summary(paper, annotated, correct, n, "onnx")


# --- action ----------------------------------------------------------------------------------------
def clip_batches(root: Path, clips: list[h2o.ActionClip], pose_source: str, object_source: str,
                 pose_root: Path | None, pose_folder: str, detector_folder: str, show_progress: bool) -> np.ndarray:
    """(N,20,135) eval clips: every frame vector, then the uniform 20-frame sampling rule."""
    out = np.zeros((len(clips), CLIP_LENGTH, 135), np.float32)
    bar = progress(len(clips), show_progress)
    for k, clip in enumerate(clips):
        v = h2o.clip_vectors(root, clip, pose_source, object_source, pose_root, pose_folder, detector_folder)
        out[k] = v[sample_indices(len(v), CLIP_LENGTH, "uniform")]
        bar.update(k + 1)
    bar.close()
    return out


def action_result(logits: np.ndarray, clips: list[h2o.ActionClip], backend: str,
                  submission: Path | None) -> dict:
    predicted = logits.argmax(-1)
    result: dict = {"backend": backend, "clips": len(clips)}
    if all(c.label is not None for c in clips):
        result["top1_accuracy"] = top1_accuracy(predicted, np.array([c.label - 1 for c in clips]))
    elif submission is None:
        raise TrainingError("this split has no labels (the hidden test list); give --submission FILE to write "
                            "the challenge file instead")
    if submission is not None:
        result["submission"] = str(write_submission({c.id: int(p) for c, p in zip(clips, predicted)}, submission))
    return result


def evaluate_action_torch(root: Path, clips: list[h2o.ActionClip], weights: Path, pose_source: str = "gt",
                          object_source: str = "gt", pose_root: Path | None = None,
                          pose_folder: str = h2o.PRED_POSE_DIR, detector_folder: str = h2o.DETECTOR_DIR,
                          submission: Path | None = None, show_progress: bool = True, model=None) -> dict:
    import torch

    from sharp_ref.action_transformer import build_action_transformer

    model = model if model is not None else build_action_transformer(weights)[0]
    frames = clip_batches(root, clips, pose_source, object_source, pose_root, pose_folder, detector_folder,
                          show_progress)
    with torch.no_grad():
        logits = model.eval()(torch.from_numpy(frames)).numpy()
    return action_result(logits, clips, "torch", submission)


def evaluate_action_onnx(root: Path, clips: list[h2o.ActionClip], onnx_path: Path, pose_source: str = "gt",
                         object_source: str = "gt", pose_root: Path | None = None,
                         pose_folder: str = h2o.PRED_POSE_DIR, detector_folder: str = h2o.DETECTOR_DIR,
                         submission: Path | None = None, show_progress: bool = True) -> dict:
    session = onnx_session(onnx_path)
    if [i.name for i in session.get_inputs()] != ["frames"]:
        raise TrainingError(f"{onnx_path}: not the action stage (expected one input named 'frames')")
    frames = clip_batches(root, clips, pose_source, object_source, pose_root, pose_folder, detector_folder,
                          show_progress)
    logits = session.run(["logits"], {"frames": frames})[0]
    return action_result(logits, clips, "onnx", submission)
