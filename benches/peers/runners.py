"""One timed block per engine: semshare (the `semshared infer` binary), ONNX Runtime, OpenVINO.

Every block is warmed up first, then runs for about `target_s` seconds inside a `CpuWatch`;
it reports the median, min, quartiles and count of its passes, the cores other processes used
meanwhile, and the steal time. A block that others disturbed (more than `other_max` cores) is
re-run, after waiting for a quiet machine, up to `retries` times; the quietest try is kept.
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from quiet import CpuWatch, wait_quiet

ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass
class Policy:
    target_s: float
    other_max: float
    retries: int
    wait: bool  # wait for a quiet machine before each block and re-run disturbed ones
    wait_timeout_s: float
    log: Callable[[str], None]


@dataclass
class Block:
    ms: float
    min_ms: float
    p25_ms: float | None
    p75_ms: float | None
    max_ms: float
    n: int
    other_cores: float
    steal_cores: float
    loadavg_1m: float
    tries: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def _measured(policy: Policy, label: str, once: Callable[[], tuple[list[float] | dict, dict]]) -> Block:
    """Runs `once()` (a timed block returning its pass times in ms, or a summary) under the
    quiet-machine policy."""
    best = None
    for attempt in range(1, max(1, policy.retries) + 1):
        if policy.wait:
            wait_quiet(policy.other_max, policy.wait_timeout_s, policy.log)
        with CpuWatch() as watch:
            times, extra = once()
        w = watch.result
        if isinstance(times, dict):
            summary = times
        else:
            ts = sorted(times)
            q = statistics.quantiles(ts, n=4) if len(ts) >= 2 else [ts[0]] * 3
            summary = dict(ms=statistics.median(ts), min_ms=ts[0], p25_ms=q[0], p75_ms=q[2],
                           max_ms=ts[-1], n=len(ts))
        block = Block(**{k: round(v, 3) if isinstance(v, float) else v for k, v in summary.items()},
                      other_cores=w.other_cores, steal_cores=w.steal_cores,
                      loadavg_1m=w.loadavg[0], tries=attempt, extra=extra)
        if best is None or block.other_cores < best.other_cores:
            best = block
        if w.other_cores <= policy.other_max or not policy.wait:
            break
        policy.log(f"  [noisy] {label}: others used {w.other_cores:.2f} cores, re-running")
    best.tries = attempt
    noisy = " (NOISY)" if best.other_cores > policy.other_max else ""
    policy.log(f"  {label:<34s} {best.ms:9.2f} ms  (min {best.min_ms:.2f}, n={best.n})  "
               f"others {best.other_cores:.2f} cores{noisy}")
    return best


def _time_calls(fn: Callable[[], object], target_s: float, warmup: int = 3, min_n: int = 5,
                max_n: int = 2000) -> list[float]:
    """Warm up, size the block from the warm-up passes, then time each call (ms)."""
    warm = []
    for _ in range(warmup):
        t = time.perf_counter()
        fn()
        warm.append(time.perf_counter() - t)
    n = int(min(max_n, max(min_n, round(target_s / max(statistics.median(warm), 1e-6)))))
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return times


# --------------------------------------------------------------------------- semshare


@dataclass
class EngineRun:
    median_ms: float
    min_ms: float | None
    max_ms: float | None
    runs: int
    kernels: str | None
    stderr: str


class Engine:
    """`semshared infer`: one warm-up pass, `--repeat N` timed passes, the median on stdout."""

    def __init__(self, binary: Path) -> None:
        self.binary = binary

    def run(self, args: list[str], threads: int, repeat: int, kernels: str | None) -> EngineRun:
        env = dict(os.environ, NO_COLOR="1", RUST_LOG="info")
        env.pop("SEMSHARE_KERNELS", None)
        if kernels:
            env["SEMSHARE_KERNELS"] = kernels
        cmd = [str(self.binary), "infer", *args, "--threads", str(threads), "--repeat", str(repeat)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        stderr = ANSI.sub("", proc.stderr)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{stderr[-2000:]}")
        median = re.search(r"forward_ms_median=([0-9.]+)", proc.stdout)
        if not median and repeat > 0:
            raise RuntimeError(f"no forward_ms_median in the output of {' '.join(cmd)}:\n{proc.stdout}")
        path = re.search(r"kernel path selected.*?kernels=(\w+)", stderr)
        timed = re.search(r"timed passes.*?runs=(\d+).*?min_ms=([0-9.]+).*?max_ms=([0-9.]+)", stderr)
        return EngineRun(
            median_ms=float(median.group(1)) if median else float("nan"),
            min_ms=float(timed.group(2)) if timed else None,
            max_ms=float(timed.group(3)) if timed else None,
            runs=int(timed.group(1)) if timed else repeat,
            kernels=path.group(1) if path else None,
            stderr=stderr,
        )

    def block(self, policy: Policy, label: str, args: list[str], threads: int,
              kernels: str | None) -> Block:
        # Size the block: a short run gives the time of one pass.
        probe = self.run(args, threads, 3, kernels)
        repeat = int(min(2000, max(5, round(policy.target_s / max(probe.median_ms / 1e3, 1e-6)))))

        def once():
            r = self.run(args, threads, repeat, kernels)
            summary = dict(ms=r.median_ms, min_ms=r.min_ms, p25_ms=None, p75_ms=None,
                           max_ms=r.max_ms, n=r.runs)
            return summary, {"kernels": r.kernels, "forced": kernels}

        return _measured(policy, label, once)


# --------------------------------------------------------------------------- peers


def ort_block(policy: Policy, label: str, onnx: Path, feeds: dict[str, np.ndarray],
              threads: int) -> tuple[Block, list[np.ndarray]]:
    """ONNX Runtime, CPU provider, all graph optimisations, `threads` intra-op threads, outputs
    bound to preallocated buffers."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(onnx), opts, providers=["CPUExecutionProvider"])
    first = sess.run(None, feeds)
    binding = sess.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    outs = []
    for meta, ref in zip(sess.get_outputs(), first):
        buf = np.empty_like(ref)
        binding.bind_output(meta.name, "cpu", 0, buf.dtype, buf.shape, buf.ctypes.data)
        outs.append(buf)

    def once():
        return _time_calls(lambda: sess.run_with_iobinding(binding), policy.target_s), {}

    block = _measured(policy, label, once)
    result = [o.copy() for o in outs]
    del binding, sess
    return block, result


def ov_block(policy: Policy, label: str, onnx: Path, feeds: dict[str, np.ndarray], threads: int,
             precision: str) -> tuple[Block, list[np.ndarray]]:
    """OpenVINO CPU plugin reading the ONNX file: latency hint, one stream, `threads` inference
    threads, the precision asked for explicitly (on bf16-capable CPUs OpenVINO's default is bf16)."""
    import openvino as ov

    core = ov.Core()
    config = {
        "PERFORMANCE_HINT": "LATENCY",
        "NUM_STREAMS": 1,
        "INFERENCE_NUM_THREADS": threads,
        "INFERENCE_PRECISION_HINT": precision,
    }
    compiled = core.compile_model(core.read_model(str(onnx)), "CPU", config)
    request = compiled.create_infer_request()

    def once():
        return _time_calls(lambda: request.infer(feeds, share_inputs=True), policy.target_s), {}

    block = _measured(policy, label, once)
    block.extra = {
        "precision": compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name(),
        "threads": int(compiled.get_property("INFERENCE_NUM_THREADS")),
        "streams": int(compiled.get_property("NUM_STREAMS")),
    }
    result = [request.get_output_tensor(i).data.copy() for i in range(len(compiled.outputs))]
    del request, compiled, core
    return block, result
