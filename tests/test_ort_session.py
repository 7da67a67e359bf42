"""runtime.core.ort_session: the one onnxruntime session factory keeps every caller's settings."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from runtime.core.ort_session import ort_session, session_options
from runtime.engines.onnxruntime_engine import session_options as engine_session_options
from runtime.gemm_peak import matmul_model

SPIN = "session.intra_op.allow_spinning"
DAZ = "session.set_denormal_as_zero"


def _has_entry(so: ort.SessionOptions, key: str) -> bool:
    try:
        so.get_session_config_entry(key)
    except RuntimeError:
        return False
    return True


def test_threads_give_one_inter_op_thread_and_quiet_logs():
    so = session_options(3)
    assert (so.intra_op_num_threads, so.inter_op_num_threads, so.log_severity_level) == (3, 1, 3)
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert session_options(3, inter_threads=2).inter_op_num_threads == 2


def test_what_a_caller_leaves_out_stays_onnxruntime_default():
    so, plain = session_options(), ort.SessionOptions()
    assert (so.intra_op_num_threads, so.inter_op_num_threads) == (plain.intra_op_num_threads, 0)
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert not _has_entry(so, SPIN) and not _has_entry(so, DAZ) and not so.enable_profiling


def test_spinning_denormals_optimisation_and_profiling_are_set_when_asked():
    so = session_options(1, allow_spinning=False, denormals_as_zero=True, optimization="disable",
                         profile_prefix="prof")
    assert so.get_session_config_entry(SPIN) == "0" and so.get_session_config_entry(DAZ) == "1"
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    assert so.enable_profiling and so.profile_file_prefix == "prof"


def test_the_engine_builds_on_the_factory_with_its_measured_choice():
    so = engine_session_options(2)
    assert (so.intra_op_num_threads, so.inter_op_num_threads, so.log_severity_level) == (2, 1, 3)
    assert so.get_session_config_entry(SPIN) == "0" and so.get_session_config_entry(DAZ) == "0"


@pytest.mark.parametrize("bad", [{"threads": 0}, {"optimization": "fast"}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        session_options(**bad)


def test_a_session_from_bytes_runs_on_cpu():
    sess = ort_session(matmul_model(4), 1)
    assert sess.get_providers() == ["CPUExecutionProvider"]
    a = np.arange(16, dtype=np.float32).reshape(4, 4)
    (y,) = sess.run(None, {"A": a, "B": np.eye(4, dtype=np.float32)})
    np.testing.assert_array_equal(y, a)
