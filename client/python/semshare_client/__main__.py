"""``python -m semshare_client roundtrip``: publish one frame pair, wait for its label maps."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image

from .ipc import DEFAULT_PREFIX, IPC_ERRORS
from .planner import FramePairRejected, LabelMapSuperseded, LabelMapWrongCamera, Planner
from .proto import CameraId, LabelMapInvalid
from .sensor import Sensor
from .wait import WaitStrategy


class CliError(Exception):
    """A failure reported as one ``error:`` line and exit code 1."""


def read_rgb_png(path: Path) -> npt.NDArray[np.uint8]:
    """An 8-bit RGB or RGBA PNG as ``(height, width, 3)`` uint8 (alpha dropped)."""
    try:
        with Image.open(path) as image:
            if image.format != "PNG" or image.mode not in ("RGB", "RGBA"):
                raise CliError(
                    f"{path} is {image.format} {image.mode}; only 8-bit RGB or RGBA PNGs"
                )
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except OSError as err:
        raise CliError(f"{path} is not a readable PNG: {err}") from err


def roundtrip(args: argparse.Namespace) -> None:
    """Publishes ``--cam120`` / ``--cam60`` as one pair and writes both label maps to
    ``--out`` as 8-bit gray PNGs of class indices (``cam120.png``, ``cam60.png``, the format
    of ``semshared infer --labels-out``) and their header timings (``roundtrip.json``)."""
    images = [read_rgb_png(args.cam120), read_rgb_png(args.cam60)]
    sizes = [(image.shape[1], image.shape[0]) for image in images]
    # The planner subscribes first: the labels services keep no history.
    planner = Planner(args.prefix, args.rig, wait=args.wait)
    sensor = Sensor(args.prefix, args.rig, sizes[0], sizes[1])
    published = sensor.publish(images[0], images[1])
    if published.delivered_to == 0:
        raise CliError(
            f"no daemon subscribes to semshare/{args.rig}/frames under prefix {args.prefix!r}: "
            "is `semshared serve` running with the same prefix and rig?"
        )
    try:
        pair = planner.wait_pair(args.timeout, sequence=published.sequence)
    except (FramePairRejected, LabelMapSuperseded, LabelMapInvalid, LabelMapWrongCamera) as err:
        raise CliError(str(err)) from err
    if pair is None:
        raise CliError(
            f"no label maps of pair {published.sequence} within {args.timeout} s "
            f"(the daemon's rig must have CAM-120 {sizes[0][0]}x{sizes[0][1]} and "
            f"CAM-60 {sizes[1][0]}x{sizes[1][1]})"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict[str, object] = {"sequence": pair.sequence}
    for label_map in (pair.cam120, pair.cam60):
        name = label_map.camera.service_part
        Image.fromarray(label_map.labels).save(args.out / f"{name}.png")
        header = label_map.header
        report[name] = {
            "width": header.width,
            "height": header.height,
            "mode": label_map.mode.name.lower(),
            "flags": header.flags,
            "model_id": f"{header.model_id:016x}",
            **label_map.timings_ns(),
        }
    (args.out / "roundtrip.json").write_text(json.dumps(report, indent=2) + "\n")
    for camera in CameraId:
        label_map = pair.cam120 if camera is CameraId.CAM120 else pair.cam60
        timings = label_map.timings_ns()
        print(
            f"{camera.service_part}: pair {label_map.sequence} "
            f"{label_map.header.width}x{label_map.header.height}, capture→received "
            f"{timings['capture_to_received_ns'] / 1e6:.1f} ms "
            f"(inference {timings['inference_ns'] / 1e6:.1f} ms)"
        )
    print(f"wrote {args.out}/cam120.png, cam60.png, roundtrip.json")


def wait_strategy(text: str) -> WaitStrategy:
    """``--wait``'s value; a bad name is refused with the allowed ones."""
    try:
        return WaitStrategy.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def parser() -> argparse.ArgumentParser:
    """The command line."""
    cli = argparse.ArgumentParser(prog="python -m semshare_client", description=__doc__)
    commands = cli.add_subparsers(dest="command", required=True)
    trip = commands.add_parser("roundtrip", help=roundtrip.__doc__)
    trip.add_argument(
        "--prefix",
        default=DEFAULT_PREFIX,
        help=f"iceoryx2 prefix, must equal the daemon's ipc.prefix (default {DEFAULT_PREFIX})",
    )
    trip.add_argument("--rig", required=True, help="rig name, as the daemon's rig.name")
    trip.add_argument("--cam120", type=Path, required=True, help="CAM-120 image (RGB/RGBA PNG)")
    trip.add_argument("--cam60", type=Path, required=True, help="CAM-60 image (RGB/RGBA PNG)")
    trip.add_argument("--out", type=Path, required=True, help="folder for the label maps")
    trip.add_argument(
        "--timeout", type=float, default=60.0, help="seconds to wait for the maps (default 60)"
    )
    trip.add_argument(
        "--wait",
        type=wait_strategy,
        default=WaitStrategy.BLOCK,
        help="how to wait for the maps: block (default), backoff, spin, predictive",
    )
    trip.set_defaults(run=roundtrip)
    return cli


def main(argv: list[str] | None = None) -> int:
    """Runs the command; 0 on success, 1 on a reported failure, 2 for bad arguments."""
    args = parser().parse_args(argv)
    try:
        args.run(args)
    except (CliError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except IPC_ERRORS as err:
        print(f"error: iceoryx2: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
