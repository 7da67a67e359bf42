"""The int8 formats' saturation arithmetic (known answers), and sharp-run's check of the CPU a variant
was validated on against the CPU it runs on (runtime.validated_cpu)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from onnx import TensorProto, helper

from export.int8_format import DEFAULT_FORMAT, FORMATS, INT16_MAX
from runtime import validated_cpu as VC
from runtime.core import contract as C
from runtime.core import cpu

SAPPHIRE_RAPIDS = {"model": "Intel(R) Xeon(R) Platinum 8480+", "machine": "x86_64", "integer_dot": "vnni",
                   "features": {**{k: True for k in cpu.FEATURE_FLAGS}, "neon": False, "arm_dotprod": False}}
SKYLAKE_SP = {"model": "Intel(R) Xeon(R) Gold 6148 CPU @ 2.40GHz", "machine": "x86_64", "integer_dot": "pmaddubsw",
              "features": {**{k: False for k in cpu.FEATURE_FLAGS}, "avx2": True, "avx512f": True, "avx512bw": True}}


@pytest.fixture
def on_cpu(monkeypatch):
    """Pretend to run on the given CPU (runtime.core.cpu.cpu_info is what every check reads)."""
    def use(info: dict) -> None:
        monkeypatch.setattr(cpu, "cpu_info", lambda: info)
    return use


# --- the formats: worst pair sums from arithmetic --------------------------------------------------------
def test_pair_sum_bounds_are_known_answers():
    # a pair of u8 activations (<= 255) times weights: u8s8 with 8-bit weights reaches 2*255*127 = 64770
    assert FORMATS["u8s8"].worst_pair_sum == 64770 > INT16_MAX and not FORMATS["u8s8"].saturation_free
    assert FORMATS["s8s8"].uses_pmaddubsw and not FORMATS["s8s8"].saturation_free  # runs as u8s8 on x86
    # 7-bit weights in [-64, 64]: 2*255*64 = 32640 <= 32767, whatever the data
    assert FORMATS["u8s8-rr"].weight_range == (-64, 64) and FORMATS["u8s8-rr"].worst_pair_sum == 32640
    assert FORMATS["u8s8-rr"].saturation_free
    # u8 x u8 never goes through a 16-bit pair sum; the int32 sum holds K <= 2**31 // 255**2 = 33025 products
    assert not FORMATS["u8u8"].uses_pmaddubsw and FORMATS["u8u8"].saturation_free
    assert FORMATS["u8u8"].max_reduction_length() == 33025
    assert DEFAULT_FORMAT.saturation_free


# --- the runtime check --------------------------------------------------------------------------------------
def _meta(validated: dict | None, fmt: str | None = "u8s8-rr", precision: str = "int8") -> dict[str, str]:
    meta = {C.META_PRECISION: precision}
    if validated is not None:
        meta[C.META_VALIDATED_CPU] = json.dumps(validated)
    if fmt is not None:
        meta[C.META_INT8_FORMAT] = json.dumps(FORMATS[fmt].describe())
    return meta


def test_same_or_richer_cpu_gives_no_warning(on_cpu):
    on_cpu(SAPPHIRE_RAPIDS)
    for validated in (SAPPHIRE_RAPIDS, SKYLAKE_SP):  # exported on either, run on the richer one
        check = VC.file_check("pose.onnx", _meta(validated), {})
        assert check["missing"] == [] and VC.warning_line([check]) is None


def test_missing_feature_is_one_line_naming_it(on_cpu):
    on_cpu(SKYLAKE_SP)
    checks = [VC.file_check("pose.onnx", _meta(SAPPHIRE_RAPIDS), {}),
              VC.file_check("depth.onnx", _meta(SAPPHIRE_RAPIDS, None, "fp16"), {})]
    assert checks[0]["missing"] == ["amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni", "avx_vnni"]
    line = VC.warning_line(checks)
    assert "\n" not in line and "pose.onnx (int8 u8s8-rr), depth.onnx" in line
    assert "amx_int8, avx512_bf16, avx512_vnni, avx_vnni" in line and "Gold 6148" in line
    assert "exact on every CPU" in line and "re-export" not in line


def test_saturating_format_says_re_export(on_cpu):
    on_cpu(SKYLAKE_SP)
    line = VC.warning_line([VC.file_check("action.onnx", _meta(SAPPHIRE_RAPIDS, "u8s8"), {})])
    assert "action.onnx (int8 u8s8)" in line and "saturate without VNNI" in line and "re-export" in line


def test_other_onnxruntime_minor_version_is_named(on_cpu):
    on_cpu(SAPPHIRE_RAPIDS)
    validated = {**SAPPHIRE_RAPIDS, "onnxruntime": "1.32.0"}
    same = VC.file_check("action.onnx", _meta(validated), {}, runtime_version="1.32.1")
    assert not same["onnxruntime_differs"] and VC.warning_line([same], "1.32.1") is None
    older = VC.file_check("action.onnx", _meta(validated), {}, runtime_version="1.31.1")
    line = VC.warning_line([older], "1.31.1")
    assert older["onnxruntime_differs"] and not older["missing"]
    assert line.startswith("action.onnx (int8 u8s8-rr) validated with onnxruntime 1.32.0 (this is 1.31.1): ")


def test_manifest_fields_stand_in_for_metadata_and_old_files_are_not_judged(on_cpu):
    on_cpu(SKYLAKE_SP)
    entry = {"validated_cpu": SAPPHIRE_RAPIDS, "int8_format": FORMATS["u8s8-rr"].describe()}
    check = VC.file_check("pose.onnx", {C.META_PRECISION: "int8"}, entry)
    assert check["int8_format"] == "u8s8-rr" and check["saturation_free"] and check["missing"]
    # contract 1.0 files (and fp32 files) record no CPU: nothing to compare, no warning
    assert VC.file_check("pose.onnx", _meta(None, None), {}) is None
    assert VC.file_check("pose.onnx", {C.META_VALIDATED_CPU: "not json"}, {}) is None


# --- the emulation of VPMADDUBSW's clipping, and the kernel of this CPU -----------------------------------
def test_emulated_pair_sums_known_answer():
    from tests.int8_emulation import pair_stats

    a = np.array([[255, 255, 0, 10]], np.uint8)  # one row of u8 activations, K = 4: pairs (0,1), (2,3)
    w = np.array([[127, 127, -64, 64], [64, 64, 64, 64]], np.int8)  # two output columns
    s = pair_stats("known", "MatMul", a, w)
    # column 0: 255*127*2 = 64770 clips to 32767 (error 32003), 0*-64 + 10*64 = 640 does not;
    # column 1 (7-bit weights): 255*64*2 = 32640 and 640, neither clips
    assert (s.pairs, s.saturated, s.worst, s.outputs, s.outputs_hit) == (4, 1, 64770, 2, 1)
    assert s.max_error == 64770 - 32767


def _matmul_integer() -> bytes:
    g = helper.make_graph([helper.make_node("MatMulInteger", ["a", "b"], ["y"])], "mmi",
                          [helper.make_tensor_value_info("a", TensorProto.UINT8, [4, 64]),
                           helper.make_tensor_value_info("b", TensorProto.INT8, [64, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.INT32, [4, 8])])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def _u8s8_product(weight: int) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(_matmul_integer(), providers=["CPUExecutionProvider"])
    return sess.run(None, {"a": np.full((4, 64), 255, np.uint8), "b": np.full((64, 8), weight, np.int8)})[0]


def test_onnxruntime_u8s8_with_7bit_weights_is_exact_on_any_cpu():
    # 64 products of 255 x (+-64): pairs of 32640 fit int16, so every kernel gives the exact sum
    assert (_u8s8_product(64) == 64 * 255 * 64).all() and (_u8s8_product(-64) == -64 * 255 * 64).all()


def test_onnxruntime_u8s8_with_8bit_weights_is_exact_with_vnni_amx_or_arm():
    dot = cpu.cpu_info()["integer_dot"]
    if dot not in ("vnni", "arm"):
        pytest.skip(f"needs AVX-512 VNNI / AVX-VNNI / AMX or ARM (this CPU: {dot}): without them onnxruntime's "
                    "u8s8 kernel clips each pair of 255 x 127 to 32767 (VPMADDUBSW), which is why the default "
                    "int8 format uses 7-bit weights; test_emulated_pair_sums_known_answer covers that arithmetic")
    assert (_u8s8_product(127) == 64 * 255 * 127).all() and (_u8s8_product(-128) == -64 * 255 * 128).all()


def test_real_layers_clip_with_8bit_weights_and_never_in_the_default_format():
    """The full-size action transformer on seeded clips: its u8 activations times 8-bit weights would clip on a
    CPU without VNNI; the default format's weights stay in [-64, 64], so no pair can."""
    import argparse

    from export import calibration_data as Q
    from export import precision as PR
    from export.action import build
    from export.int8_format import weights_outside_range
    from export.writer import trace
    from tests.int8_emulation import saturation_report

    (stage,) = build(argparse.Namespace())
    model = trace(stage)
    clips = Q.synthetic_action_feeds(8)
    full, _ = PR.to_int8(model, clips[:6], FORMATS["u8s8"])
    default, _ = PR.to_int8(model, clips[:6], DEFAULT_FORMAT)
    assert weights_outside_range(default, DEFAULT_FORMAT) == []
    assert weights_outside_range(full, DEFAULT_FORMAT)  # 8-bit weights do leave [-64, 64]
    clipped = saturation_report(full, clips[6])
    safe = saturation_report(default, clips[6])
    print("emulated VPMADDUBSW, action u8s8:", clipped.summary(), f"{DEFAULT_FORMAT.name}:", safe.summary())
    assert len(safe.layers) == len(clipped.layers) >= 6  # every integer MatMul/Gemm of the transformer
    assert clipped.saturated > 0 and clipped.layers_hit >= 1 and clipped.worst > INT16_MAX
    assert safe.saturated == 0 and safe.worst <= DEFAULT_FORMAT.worst_pair_sum <= INT16_MAX
