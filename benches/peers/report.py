"""The ratios of a row and the markdown page of a run (results.md)."""

from __future__ import annotations

NETWORKS = {"lraspp": "LR-ASPP", "pwcnet": "PWC-Net"}
PEERS = ("onnxruntime", "openvino_f32")  # the ratio's denominator: the faster of these


def _median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def combine_rounds(row: dict) -> None:
    """`row["blocks"]`: per engine, the first round's block with `ms` the median over the rounds
    (`ms_rounds` beside it) and `other_cores` the most any round saw; `row["ratio_rounds"]`:
    semshare over the faster f32 peer in each round (the engines took turns within a round)."""
    rounds = row["rounds"]
    row["blocks"] = {}
    for name in rounds[0]:
        per_round = [r[name]["ms"] for r in rounds]
        block = dict(rounds[0][name])
        block["ms"] = _median(per_round)
        block["ms_rounds"] = per_round
        block["other_cores"] = max(r[name]["other_cores"] for r in rounds)
        row["blocks"][name] = block
    row["ratio_rounds"] = [
        round(r["semshare"]["ms"] / min(r[p]["ms"] for p in PEERS if p in r), 3) for r in rounds
    ]


def add_ratios(row: dict) -> None:
    """semshare (and its AVX2 path) over the faster f32 peer; the peer's name beside it."""
    blocks = row["blocks"]
    peer = min((p for p in PEERS if p in blocks), key=lambda p: blocks[p]["ms"])
    row["faster_peer"] = peer
    row["faster_peer_ms"] = blocks[peer]["ms"]
    for name in ("semshare", "semshare_avx2"):
        if name in blocks:
            row[f"ratio_{name}"] = round(blocks[name]["ms"] / blocks[peer]["ms"], 3)
    row["others_max_cores"] = max(b["other_cores"] for b in blocks.values())


def _ms(blocks: dict, name: str) -> str:
    return f"{blocks[name]['ms']:.1f}" if name in blocks else "–"


def _peak_shares(row: dict, peak: dict | None) -> str:
    """semshare's and the faster peer's convolution GFLOP/s as shares of the FMA peak."""
    if not peak or not row.get("conv_gflop"):
        return "–"
    blocks = row["blocks"]
    shares = [row["conv_gflop"] / (blocks[name]["ms"] / 1e3) / peak["gflops"]
              for name in ("semshare", row["faster_peer"])]
    return " / ".join(f"{100 * s:.0f} %" for s in shares)


def markdown(result: dict) -> str:
    mach, eng, vers, st = result["machine"], result["engine"], result["versions"], result["settings"]
    peaks = result.get("fma_peak", {})
    flags = mach["flags"]
    avx2_beside = "semshare_avx2" in eng["variants"]
    bf16 = st["bf16"]
    have = [f for f, on in flags.items() if on]
    lack = [f for f, on in flags.items() if not on]
    lines = [
        f"# semshare and its peers, {result['started_utc'][:16].replace('T', ' ')} UTC",
        "",
        f"- CPU: **{mach['cpu']}**, {mach['logical_cpus']} logical CPUs; has {' '.join(have) or '–'}"
        + (f"; lacks {' '.join(lack)}" if lack else "") + f" (Linux {mach['kernel']})",
        f"- semshare kernel path (as `semshared` logged it): **{eng['kernels']}**"
        + ("; `SEMSHARE_KERNELS=avx2` timed beside it" if avx2_beside else ""),
        f"- semshare: `{eng['binary']}` built {eng['binary_mtime_utc']}"
        + (f" from the tree {eng['git']}" if eng.get("built_from_tree", True)
           else f", **not rebuilt** (the tree is {eng['git']}; the binary may be other code)"),
        f"- peers: ONNX Runtime {vers['onnxruntime']}, OpenVINO {vers['openvino']}"
        + ("" if bf16 else " (bf16 not timed: the CPU has neither avx512_bf16 nor amx_bf16)")
        + f"; ONNX from torch {vers['torch']}, torchvision {vers['torchvision']}; Python {mach['python']}",
        (f"- {st['rounds']} rounds: the engines took turns, one block each per round; each cell is the median "
         "of the rounds' medians, and the ratio's range and median over the rounds are beside it (the ratio "
         "within a round is the one to trust on a host whose speed drifts)" if st.get("rounds", 1) > 1 else
         "- one round"),
        f"- each cell: median of the passes of a ~{st['target_s']:g} s block after warm-up, batch 1, random "
        "weights shared by all; ratio = semshare / the faster of ONNX Runtime and OpenVINO f32 "
        "(below 1: semshare is faster)",
        "- semshare runs `semshared infer` from the u8 PNG (LR-ASPP: normalising stem, network, fused "
        "upsample + argmax to u8 labels; PWC-Net: ptlflow's pipeline to flow in pixels); the peers run "
        "the exported network from the already normalised f32 tensor to full-resolution logits / flow",
        *([f"- FMA peak (`fma-peak`, register-only FMA chains, {next(iter(peaks.values()))['isa']}): "
           + ", ".join(f"{p['gflops']:.1f} GFLOP/s on {t} thread{'s' if t != '1' else ''}"
                       for t, p in peaks.items())
           + "; share of it = the network's convolution FLOPs (2 per multiply-add, counted by torch "
           "hooks) per second over the peak"] if peaks else []),
        "- others = cores used by other processes during the row's noisiest block; "
        + (f"a block above {st['other_max']:g} was re-run (up to {st['retries']} tries)"
           if st["wait_quiet"] else "**not waited for a quiet machine (--no-wait-quiet)**")
        + f"; load average {result['loadavg_start'][0]:.2f} at the start, "
        f"{result.get('loadavg_end', result['loadavg_start'])[0]:.2f} at the end",
        "",
    ]
    head = ["network", "input", "threads", "semshare ms"]
    if avx2_beside:
        head.append("semshare avx2 ms")
    head += ["ONNX Runtime ms", "OpenVINO f32 ms"]
    if bf16:
        head.append("OpenVINO bf16 ms")
    if peaks:
        head.append("share of the FMA peak: semshare / faster peer")
    head.append("semshare / faster peer")
    if avx2_beside:
        head.append("avx2 / faster peer")
    head.append("others (cores)")
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|---|---|" + "---:|" * (len(head) - 2))
    for row in result["rows"]:
        b = row["blocks"]
        peer = "ORT" if row["faster_peer"] == "onnxruntime" else "OV"
        cells = [NETWORKS.get(row["network"], row["network"]), row["input"].replace("x", "×"),
                 str(row["threads"]), f"**{_ms(b, 'semshare')}**"]
        if avx2_beside:
            cells.append(_ms(b, "semshare_avx2"))
        cells += [_ms(b, "onnxruntime"), _ms(b, "openvino_f32")]
        if bf16:
            cells.append(_ms(b, "openvino_bf16"))
        if peaks:
            cells.append(_peak_shares(row, peaks.get(str(row["threads"]))))
        spread = row.get("ratio_rounds", [])
        cells.append(f"{row['ratio_semshare']:.2f} (vs {peer})"
                     + (f"; rounds {min(spread):.2f}–{max(spread):.2f}, median {_median(spread):.2f}"
                        if len(spread) > 1 else ""))
        if avx2_beside:
            cells.append(f"{row['ratio_semshare_avx2']:.2f}")
        cells.append(f"{row['others_max_cores']:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    if result["checks"]:
        lines += ["", "Same computation (engine against ONNX Runtime on the same input):"]
        for c in result["checks"]:
            if "semshare_labels_equal_ort_argmax" in c:
                what = f"labels equal to ONNX Runtime's argmax: {100 * c['semshare_labels_equal_ort_argmax']:.2f} %"
            else:
                what = (f"flow differs from ONNX Runtime's by {c['semshare_flow_vs_ort_mean_epe_px']:.2e} px "
                        f"(mean end-point error; mean flow {c['ort_flow_mean_magnitude_px']:.2f} px)")
            lines.append(f"- {NETWORKS.get(c['network'], c['network'])} {c['input'].replace('x', '×')}: "
                         f"{what}; OpenVINO f32 vs ONNX Runtime max |Δ| {c['openvino_f32_vs_ort_max_abs']:.2e}")
    return "\n".join(lines) + "\n"
