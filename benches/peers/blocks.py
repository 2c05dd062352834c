"""Per block of LR-ASPP MobileNetV3-large: the engine's trace beside ONNX Runtime's node profile.

    benches/peers/.venv/bin/python benches/peers/blocks.py --size 960x604 --threads 1 --repeat 10

Needs the files `run.sh` leaves in `target/peers/work/` (the ONNX export, the weights, the test
image): run `run.sh --sizes WxH` once first. The engine runs `semshared infer` with
`RUST_LOG=semshare_service=trace` (its per-block spans); ONNX Runtime runs the same network with
`enable_profiling` (its per-node kernel times). The engines take turns `--rounds` times, and
each block's time is the median over the rounds of its mean per pass. Both have their
profiling on, so the totals are a little higher than `run.sh`'s. The table maps ONNX node names
(`/backbone/features.N/...`, `/classifier/...`) onto the engine's spans (`features{index=N}`,
`lraspp_head`, `upsample_argmax`).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import nets  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
ANSI = re.compile(r"\x1b\[[0-9;]*m")
# `... features{index=2}: semshare_service::model::mobilenet_v3: close time.busy=9.51ms ...`
SPAN_CLOSE = re.compile(r"(\S+): semshare_service::\S+: close time\.busy=([0-9.]+)(ns|µs|us|ms|s)\b")
UNIT = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}


def engine_block(span_path: str) -> str | None:
    """The table row of a closed span (its path of spans), or None for inner spans."""
    leaf = span_path.split(":")[-1]
    if m := re.fullmatch(r"features\{index=(\d+)\}", leaf):
        return f"features.{m.group(1)}"
    if leaf in ("features.0", "lraspp_head", "upsample_argmax", "mobilenet_v3_large"):
        return leaf
    return None


def engine_round(binary: Path, weights: Path, image: Path, threads: int, repeat: int) -> dict[str, float]:
    env = dict(os.environ, RUST_LOG="semshare_service=trace", NO_COLOR="1")
    proc = subprocess.run(
        [str(binary), "infer", "--weights", str(weights), "--image", str(image),
         "--threads", str(threads), "--repeat", str(repeat)],
        capture_output=True, text=True, env=env, check=True)
    totals: dict[str, float] = collections.defaultdict(float)
    for line in (proc.stdout + proc.stderr).splitlines():
        m = SPAN_CLOSE.search(ANSI.sub("", line))
        if m and (block := engine_block(m.group(1))):
            totals[block] += float(m.group(2)) * UNIT[m.group(3)]
    # `--repeat N` runs N timed passes after one warm-up pass.
    return {k: v / (repeat + 1) for k, v in totals.items()}


def scope_block(scopes: list[str]) -> str:
    """The table row of an ONNX node from its torch name scopes (`net.backbone.N`, ...)."""
    for scope in scopes:
        if m := re.fullmatch(r"net\.backbone\.(\d+)", scope):
            return f"features.{m.group(1)}"
        if scope == "net.classifier":
            return "lraspp_head"
    return "upsample_argmax"  # the final resize


def onnx_blocks(onnx_path: Path) -> dict[str, str]:
    """Node and output names of the exported graph → table row (ONNX Runtime's profile names a
    node after its output, with suffixes such as `_nchwc` for the layouts it chose)."""
    import ast

    import onnx

    model = onnx.load(str(onnx_path), load_external_data=False)
    blocks = {}
    for node in model.graph.node:
        props = {p.key: p.value for p in node.metadata_props}
        scopes = ast.literal_eval(props.get("pkg.torch.onnx.name_scopes", "[]"))
        block = scope_block(scopes)
        for name in [node.name, *node.output]:
            blocks[name] = block
    return blocks


def ort_block_name(node: str, blocks: dict[str, str]) -> str:
    base = node.removesuffix("_kernel_time")
    for candidate in (base, base.removesuffix("_nchwc"), re.sub(r"_token_\d+$", "", base)):
        if candidate in blocks:
            return blocks[candidate]
    return "layout reorders"  # ReorderInput/ReorderOutput that ONNX Runtime inserted


def ort_round(onnx: Path, feeds: dict[str, np.ndarray], threads: int, repeat: int,
              blocks: dict[str, str]) -> dict[str, float]:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    with tempfile.TemporaryDirectory() as tmp:
        opts.enable_profiling = True
        opts.profile_file_prefix = str(Path(tmp) / "ort")
        sess = ort.InferenceSession(str(onnx), opts, providers=["CPUExecutionProvider"])
        for _ in range(repeat + 1):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    totals: dict[str, float] = collections.defaultdict(float)
    runs = 0
    for e in events:
        if e.get("cat") == "Session" and e.get("name") == "model_run":
            runs += 1
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            totals[ort_block_name(e["name"], blocks)] += e["dur"] / 1e3
    backbone = sum(v for k, v in totals.items() if k.startswith("features."))
    totals["mobilenet_v3_large"] = backbone
    return {k: v / max(runs, 1) for k, v in totals.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="960x604", help="WxH of a network run.sh exported")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=10, help="passes per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--semshared", type=Path, default=REPO / "target/release/semshared")
    ap.add_argument("--work", type=Path, default=REPO / "target/peers/work")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    onnx, weights, image = (args.work / f"lraspp_{w}x{h}.onnx", args.work / "lraspp.safetensors",
                            args.work / f"image_{w}x{h}.png")
    for path in (onnx, weights, image, args.semshared):
        if not path.exists():
            sys.exit(f"blocks.py: {path} is missing (run `benches/peers/run.sh --sizes {args.size}` "
                     "and `cargo build --release` first)")
    feeds = {"image": nets.normalised(nets.test_image(h, w, 1))}
    blocks = onnx_blocks(onnx)
    ours: dict[str, list[float]] = collections.defaultdict(list)
    theirs: dict[str, list[float]] = collections.defaultdict(list)
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds} ...", file=sys.stderr)
        for k, v in engine_round(args.semshared, weights, image, args.threads, args.repeat).items():
            ours[k].append(v)
        for k, v in ort_round(onnx, feeds, args.threads, args.repeat, blocks).items():
            theirs[k].append(v)

    def order(name: str) -> tuple[int, int]:
        if m := re.fullmatch(r"features\.(\d+)", name):
            return (0, int(m.group(1)))
        rest = ["mobilenet_v3_large", "lraspp_head", "upsample_argmax", "layout reorders"]
        return (1, rest.index(name))

    print(f"LR-ASPP {w}×{h}, {args.threads} thread(s), ms per pass, median of {args.rounds} rounds "
          f"of {args.repeat} passes, profiling on in both\n")
    print("| block | semshare | ONNX Runtime | semshare / ORT |")
    print("|---|---:|---:|---:|")
    for name in sorted(set(ours) | set(theirs), key=order):
        o = statistics.median(ours[name]) if ours[name] else None
        t = statistics.median(theirs[name]) if theirs[name] else None
        label = "backbone (sum)" if name == "mobilenet_v3_large" else name
        ratio = f"{o / t:.2f}" if o and t else "–"
        print(f"| {label} | {o or 0:.2f} | {t or 0:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
