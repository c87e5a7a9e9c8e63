"""onnxruntime sessions: the execution provider a user picks with one flag, and threads.

``--provider cpu`` (default) runs everywhere; ``cuda`` and ``tensorrt`` need the GPU build of
onnxruntime (``onnxruntime-gpu``, or NVIDIA's Jetson wheels) and fall back to the CPU for any op
they do not take. Only the CPU provider is tested by this project.

Intra-op threads spin while they wait for the next op of a run (a thread woken from sleep for
each of a detector's ~100 small ops costs more than the op: the int8 detector alone took 12-13 ms
with spinning against 14-16 ms without, YOLO26n 29 against 31-32 ms, 2-core AMD EPYC), and stop
spinning when the run ends (``session.force_spinning_stop``): onnxruntime's default keeps them busy
for a while after each run, and with several sessions in one process (detector, refiner,
ActivityNet, a bench's compare graphs) on a small CPU those idle threads took the cores from the
next session: on a 2-core machine, interleaved graphs each ran up to 2 times slower than alone.
"""

from __future__ import annotations

import onnxruntime as ort

from common.errors import ConfigError

PROVIDERS = {
    "cpu": ["CPUExecutionProvider"],
    "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
}
PROVIDER_NAMES = tuple(PROVIDERS)

ort.set_default_logger_severity(3)  # errors only: no per-session notes on the console


def check_provider(provider: str) -> list[str]:
    """The onnxruntime providers of a ``--provider`` name; ConfigError where this build lacks it."""
    if provider not in PROVIDERS:
        raise ConfigError(f"expected --provider in {PROVIDER_NAMES}, got {provider!r}")
    wanted = PROVIDERS[provider]
    have = ort.get_available_providers()
    if wanted[0] not in have:
        raise ConfigError(f"expected onnxruntime with {wanted[0]} for --provider {provider}, got one with {have} "
                          "(install the GPU build of onnxruntime for this board)")
    return wanted


def session(graph: bytes, threads: int = 1, provider: str = "cpu") -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
    opts.add_session_config_entry("session.force_spinning_stop", "1")
    return ort.InferenceSession(graph, sess_options=opts, providers=check_provider(provider))
