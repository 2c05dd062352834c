"""semshare against its peers on this machine: LR-ASPP MobileNetV3-large (and PWC-Net), batch 1.

Run through `benches/peers/run.sh [options]` (it makes the venv). For every network, input size
and thread count, back to back: semshare (`semshared infer`, its default kernel path and, on an
AVX-512 CPU, `SEMSHARE_KERNELS=avx2` beside it), ONNX Runtime, OpenVINO f32 and, where the CPU
has bf16 hardware, OpenVINO bf16; all on the same random weights. Writes results.json and
results.md (one table of medians and ratios) to --out.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # torch's OpenMP threads must not spin between blocks

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

import nets  # noqa: E402
import report  # noqa: E402
from quiet import loadavg, wait_quiet  # noqa: E402
from runners import Engine, Policy, ort_block, ov_block  # noqa: E402

REPO = nets.REPO
DEFAULT_ENGINE = REPO / "target" / "release" / "semshared"
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


def log(msg: str) -> None:
    print(msg, flush=True)


def size(text: str) -> tuple[int, int]:
    """`960x604` (W×H) → (960, 604)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is no WxH size (e.g. 960x604)") from None
    return w, h


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=size, default=[(960, 604), (1920, 1208)],
                    metavar="WxH", help="LR-ASPP input sizes (default: 960x604 1920x1208)")
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2], help="default: 1 2")
    ap.add_argument("--pwcnet-sizes", nargs="*", type=size, default=[(384, 242)], metavar="WxH",
                    help="PWC-Net (NVlabs layout) input sizes (default: 384x242; none: no PWC-Net)")
    ap.add_argument("--no-pwcnet", action="store_true", help="time LR-ASPP only")
    ap.add_argument("--target-s", type=float, default=3.0,
                    help="timed seconds per block, after warm-up (default: 3)")
    ap.add_argument("--bf16", choices=("auto", "on", "off"), default="auto",
                    help="OpenVINO bf16: auto = where the CPU has avx512_bf16 or amx_bf16")
    ap.add_argument("--out", type=Path, default=REPO / "target" / "peers",
                    help="where results.json, results.md and the exported files go (default: target/peers)")
    ap.add_argument("--engine", type=Path, default=DEFAULT_ENGINE,
                    help="the semshared binary (default: target/release/semshared, built from the tree first)")
    ap.add_argument("--no-build", action="store_true",
                    help="time target/release/semshared as it is, without `cargo build` first (the table then "
                         "says that the binary may not be the tree's code)")
    ap.add_argument("--other-max", type=float, default=0.25,
                    help="cores other processes may use during a block before it is re-run (default: 0.25)")
    ap.add_argument("--retries", type=int, default=4, help="tries per block on a busy machine (default: 4)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="time every row this many times, the engines taking turns each round, and report "
                         "the median of the rounds and the range of the ratio over them: for a host whose "
                         "speed drifts within minutes (default: 1)")
    ap.add_argument("--wait-timeout-s", type=float, default=600.0,
                    help="how long to wait for a quiet machine before a block (default: 600)")
    ap.add_argument("--no-wait-quiet", action="store_true",
                    help="neither wait for a quiet machine nor re-run disturbed blocks (others' use is still reported)")
    ap.add_argument("--reexport", action="store_true", help="export the ONNX files again even if cached")
    return ap.parse_args()


# --------------------------------------------------------------------------- machine and versions


def machine() -> dict:
    model, flags = "unknown", set()
    with open("/proc/cpuinfo") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "flags": {flag: flag in flags for flag in CPU_FLAGS},
        "kernel": platform.release(),
        "python": platform.python_version(),
    }


def versions() -> dict:
    import onnx
    import onnxruntime
    import openvino
    import torchvision

    return {
        "onnxruntime": onnxruntime.__version__,
        "openvino": openvino.get_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "onnx": onnx.__version__,
        "numpy": np.__version__,
    }


def git_state() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()

    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def ensure_engine(args: argparse.Namespace) -> tuple[Path, bool]:
    """The engine binary, and whether it was built from the tree just now. The default binary is
    rebuilt every run (a no-op when it is current), so the table's tree is the code it timed;
    a binary given with `--engine`, or the default one with `--no-build`, is timed as it is."""
    binary = args.engine
    if binary != DEFAULT_ENGINE:
        if not binary.exists():
            sys.exit(f"--engine {binary}: no such file")
        return binary, False
    if args.no_build and binary.exists():
        return binary, False
    cmd = ["cargo", "build", "--release", "-p", "semshare-service", "--bin", "semshared"]
    log(f"building the engine: {' '.join(cmd)}")
    subprocess.run(cmd, cwd=REPO, check=True)
    if not binary.exists():
        sys.exit(f"{binary} is missing after the build")
    return binary, True


def fma_peak(threads: list[int]) -> dict[str, dict]:
    """The machine's FMA peak per thread count (`fma-peak`, built here when missing): what the
    table's "share of the FMA peak" is a share of."""
    binary = REPO / "target" / "release" / "fma-peak"
    if not binary.exists():
        cmd = ["cargo", "build", "--release", "-p", "semshare-benches", "--bin", "fma-peak"]
        log(f"building the FMA peak probe: {' '.join(cmd)}")
        subprocess.run(cmd, cwd=REPO, check=True)
    peaks = {}
    for t in threads:
        run = subprocess.run([str(binary), "--threads", str(t), "--seconds", "1"],
                             capture_output=True, text=True, check=True)
        peaks[str(t)] = json.loads(run.stdout)
        log(f"FMA peak, {t} thread(s): {peaks[str(t)]['gflops']:.1f} GFLOP/s ({peaks[str(t)]['isa']})")
    return peaks


# --------------------------------------------------------------------------- files


def state_hash(net: torch.nn.Module) -> str:
    digest = hashlib.sha256()
    for key, value in net.state_dict().items():
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def cached_onnx(model: torch.nn.Module, inputs: tuple[torch.Tensor, ...], path: Path, key: str,
                input_names: list[str], output_names: list[str], reexport: bool) -> str:
    """Exports unless `path` was exported from the same weights, shapes and torch before."""
    stamp = path.with_suffix(".key")
    full_key = f"{key} {[tuple(x.shape) for x in inputs]} torch {torch.__version__}"
    if not reexport and path.exists() and stamp.exists() and stamp.read_text() == full_key:
        return "cached"
    t = time.perf_counter()
    with torch.no_grad():
        how = nets.export_onnx(model, inputs, path, input_names, output_names, log)
    stamp.write_text(full_key)
    return f"{how} ({time.perf_counter() - t:.0f} s)"


def read_flo(path: Path) -> np.ndarray:
    """Middlebury .flo → (2, H, W)."""
    with open(path, "rb") as f:
        if f.read(4) != b"PIEH":
            raise ValueError(f"{path}: no .flo magic")
        w, h = (int(v) for v in np.fromfile(f, np.int32, 2))
        return np.fromfile(f, np.float32, h * w * 2).reshape(h, w, 2).transpose(2, 0, 1)


# --------------------------------------------------------------------------- main


def main() -> None:
    args = parse_args()
    out: Path = args.out.resolve()
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    started = dt.datetime.now(dt.timezone.utc)
    mach = machine()
    flags = mach["flags"]
    has_avx512 = flags["avx512f"]
    bf16 = args.bf16 == "on" or (args.bf16 == "auto" and (flags["avx512_bf16"] or flags["amx_bf16"]))
    pwc_sizes = [] if args.no_pwcnet else args.pwcnet_sizes
    policy = Policy(target_s=args.target_s, other_max=args.other_max, retries=args.retries,
                    wait=not args.no_wait_quiet, wait_timeout_s=args.wait_timeout_s, log=log)

    log(f"CPU: {mach['cpu']} ({mach['logical_cpus']} logical CPUs); "
        + " ".join(f"{k}={'yes' if v else 'no'}" for k, v in flags.items()))
    if max(args.threads) > (mach["logical_cpus"] or 1):
        log(f"[warn] {max(args.threads)} threads on {mach['logical_cpus']} logical CPUs")
    binary, built = ensure_engine(args)
    engine = Engine(binary)
    vers = versions()
    log("peers: " + ", ".join(f"{k} {v}" for k, v in vers.items()))

    # Weights (the engine's file and the ONNX graphs come from the same modules).
    torch.set_num_threads(max(args.threads))
    seg = nets.lraspp()
    seg_key = state_hash(seg)
    seg_weights = work / "lraspp.safetensors"
    nets.save_weights(seg, seg_weights, "torchvision lraspp_mobilenet_v3_large, num_classes=6")
    pwc = pwc_weights = pwc_key = None
    if pwc_sizes:
        pwc = nets.pwcnet()
        pwc_key = state_hash(pwc)
        pwc_weights = work / "pwcnet.safetensors"
        nets.save_weights(pwc, pwc_weights, "PWC-Net, NVlabs names (train/semshare_train/pwcnet.py)")

    # The kernel path the engine selects (and the forced AVX2 path on an AVX-512 CPU).
    probe_png = work / "probe_64x96.png"
    nets.write_png(nets.test_image(64, 96, 0), probe_png)
    probe_args = ["--weights", str(seg_weights), "--image", str(probe_png)]
    kernels = engine.run(probe_args, 1, 0, None).kernels
    variants: list[tuple[str, str | None]] = [("semshare", None)]
    if has_avx512 and kernels != "avx2":
        forced = engine.run(probe_args, 1, 0, "avx2").kernels
        variants.append(("semshare_avx2", "avx2"))
        log(f"semshare kernel path: {kernels} (default); {forced} beside it (SEMSHARE_KERNELS=avx2)")
    else:
        log(f"semshare kernel path: {kernels} (default)")

    result = {
        "started_utc": started.isoformat(timespec="seconds"),
        "machine": mach,
        "engine": {"binary": str(engine.binary), "git": git_state(), "built_from_tree": built, "kernels": kernels,
                   "variants": [name for name, _ in variants],
                   "binary_mtime_utc": dt.datetime.fromtimestamp(engine.binary.stat().st_mtime, dt.timezone.utc)
                   .isoformat(timespec="seconds")},
        "versions": vers,
        "settings": {"target_s": args.target_s, "other_max": args.other_max, "retries": args.retries,
                     "rounds": args.rounds,
                     "wait_quiet": policy.wait, "threads": args.threads, "bf16": bf16,
                     "sizes": [f"{w}x{h}" for w, h in args.sizes],
                     "pwcnet_sizes": [f"{w}x{h}" for w, h in pwc_sizes]},
        "loadavg_start": loadavg(),
        "checks": [],
        "rows": [],
    }
    if policy.wait:
        log(f"waiting for a quiet machine (others < {args.other_max} cores) ...")
        wait_quiet(args.other_max, args.wait_timeout_s, log)
    result["fma_peak"] = fma_peak(args.threads)

    def save() -> None:
        result["loadavg_end"] = loadavg()
        (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
        (out / "results.md").write_text(report.markdown(result))

    jobs = [("lraspp", w, h) for w, h in args.sizes] + [("pwcnet", w, h) for w, h in pwc_sizes]
    for network, w, h in jobs:
        log(f"== {network} {w}x{h}")
        if network == "lraspp":
            rgb = nets.test_image(h, w, 1)
            png = work / f"image_{w}x{h}.png"
            nets.write_png(rgb, png)
            feeds = {"image": nets.normalised(rgb)}
            onnx = work / f"lraspp_{w}x{h}.onnx"
            how = cached_onnx(nets.SegLogits(seg).eval(), (torch.from_numpy(feeds["image"]),), onnx,
                              seg_key, ["image"], ["logits"], args.reexport)
            engine_args = ["--weights", str(seg_weights), "--image", str(png)]
            check_args = engine_args + ["--labels-out", str(work / f"labels_{w}x{h}.png")]
            flops = nets.conv_flops(seg.eval(), (torch.from_numpy(feeds["image"]),))
        else:
            a = nets.test_image(h, w, 2)
            b = nets.shifted(a, 3)
            pngs = [work / f"pair_{w}x{h}_a.png", work / f"pair_{w}x{h}_b.png"]
            nets.write_png(a, pngs[0])
            nets.write_png(b, pngs[1])
            feeds = {"a": nets.unit_rgb(a), "b": nets.unit_rgb(b)}
            onnx = work / f"pwcnet_{w}x{h}.onnx"
            how = cached_onnx(nets.FlowPipeline(pwc).eval(),
                              tuple(torch.from_numpy(v) for v in feeds.values()), onnx, pwc_key,
                              ["a", "b"], ["flow"], args.reexport)
            engine_args = ["--model", "pwcnet", "--weights", str(pwc_weights), "--pair", *map(str, pngs)]
            check_args = engine_args + ["--flow-out", str(work / f"flow_{w}x{h}.flo")]
            flops = nets.conv_flops(nets.FlowPipeline(pwc).eval(), tuple(torch.from_numpy(v) for v in feeds.values()))
        log(f"  ONNX: {onnx.name} ({how})")
        engine.run(check_args, max(args.threads), 0, None)  # outputs for the agreement check

        peer_out = None
        for threads in args.threads:
            row = {"network": network, "input": f"{w}x{h}", "threads": threads, "rounds": [],
                   "conv_gflop": round(flops / 1e9, 3)}
            for r in range(max(1, args.rounds)):
                tag = f" t={threads}" + (f" round {r + 1}/{args.rounds}" if args.rounds > 1 else "")
                blocks = {}
                for name, forced in variants:
                    blocks[name] = engine.block(policy, f"{name}{tag}", engine_args, threads, forced).as_dict()
                block, peer_out = ort_block(policy, f"onnxruntime{tag}", onnx, feeds, threads)
                blocks["onnxruntime"] = block.as_dict()
                precisions = ["f32"] + (["bf16"] if bf16 else [])
                for precision in precisions:
                    block, ov_out = ov_block(policy, f"openvino {precision}{tag}", onnx, feeds,
                                             threads, precision)
                    blocks[f"openvino_{precision}"] = block.as_dict()
                    if precision == "f32" and threads == args.threads[0] and r == 0:
                        ov_diff = float(np.max(np.abs(ov_out[0] - peer_out[0])))
                row["rounds"].append(blocks)
            report.combine_rounds(row)
            report.add_ratios(row)
            result["rows"].append(row)
            save()

        # Do they compute the same thing? Engine vs ONNX Runtime, OpenVINO f32 vs ONNX Runtime.
        check = {"network": network, "input": f"{w}x{h}", "onnx_export": how,
                 "openvino_f32_vs_ort_max_abs": ov_diff}
        if network == "lraspp":
            labels = np.asarray(Image.open(work / f"labels_{w}x{h}.png"))
            check["semshare_labels_equal_ort_argmax"] = round(
                float(np.mean(labels == peer_out[0][0].argmax(0))), 5)
        else:
            flow = read_flo(work / f"flow_{w}x{h}.flo")
            check["semshare_flow_vs_ort_mean_epe_px"] = float(np.mean(np.linalg.norm(flow - peer_out[0][0], axis=0)))
            check["ort_flow_mean_magnitude_px"] = round(float(np.mean(np.linalg.norm(peer_out[0][0], axis=0))), 3)
        log("  check: " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                  for k, v in check.items() if k not in ("network", "input")))
        result["checks"].append(check)
        save()

    result["finished_utc"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    save()
    log("")
    log((out / "results.md").read_text())
    log(f"wrote {out / 'results.md'} and {out / 'results.json'}")


if __name__ == "__main__":
    main()
