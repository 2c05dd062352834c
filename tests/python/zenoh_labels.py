"""A Zenoh client in another language, written from proto/README.md alone ("Over the network").

    zenoh_labels.py read --connect tcp/HOST:PORT --rig RIG --count N
        Subscribes to semshare/RIG/labels/* and prints one JSON line per label map received
        (camera, sequence, width, height, mode, FNV-1a of the labels as 16 hex digits), after
        checking the header as LabelMapHeader::validate does. Exits 1 on a malformed sample.
    zenoh_labels.py garbage --connect tcp/HOST:PORT --rig RIG
        Puts five malformed samples on semshare/RIG/labels/cam120 (0.2 s apart, so a receiving
        bridge sees each one) and prints one line naming each.

The system tests (tests/tests/bridge.rs) run both against `semshare-bridge`.
"""

import argparse
import json
import struct
import sys
import time

import zenoh

# LabelMapHeader, semshare.LabelMapHeader.v2: 96 bytes, little-endian.
HEADER = struct.Struct("<IIQQQQQQIIIIIIQQ")
FIELDS = (
    "magic version sequence capture_timestamp_ns receive_timestamp_ns "
    "inference_start_timestamp_ns publish_timestamp_ns model_id camera_id width height "
    "class_table_id mode flags branch_end_timestamp_ns join_end_timestamp_ns"
).split()
MAGIC = int.from_bytes(b"SSLM", "little")
CAMERAS = {0: "cam120", 1: "cam60"}
SCHEMA = "application/octet-stream;semshare.LabelMapHeader.v2"


def fnv1a(data: bytes) -> str:
    h = 0xCBF29CE484222325
    for byte in data:
        h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def session(endpoint: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def decode(payload: bytes) -> dict:
    if len(payload) < HEADER.size:
        raise ValueError(f"{len(payload)} bytes, shorter than the header")
    header = dict(zip(FIELDS, HEADER.unpack_from(payload)))
    labels = payload[HEADER.size:]
    if header["magic"] != MAGIC or header["version"] != 2:
        raise ValueError(f"magic {header['magic']:#x} version {header['version']}")
    if header["camera_id"] not in CAMERAS or header["class_table_id"] != 1:
        raise ValueError(f"camera {header['camera_id']} class table {header['class_table_id']}")
    if not (1 <= header["width"] <= 8192 and 1 <= header["height"] <= 8192):
        raise ValueError(f"size {header['width']}x{header['height']}")
    if len(labels) != header["width"] * header["height"]:
        raise ValueError(f"{len(labels)} label bytes for {header['width']}x{header['height']}")
    if max(labels, default=0) > 5:
        raise ValueError(f"class index {max(labels)} outside class table 1")
    return {
        "camera": CAMERAS[header["camera_id"]],
        "sequence": header["sequence"],
        "width": header["width"],
        "height": header["height"],
        "mode": header["mode"],
        "labels_fnv1a": fnv1a(labels),
    }


def read(args) -> int:
    with session(args.connect) as zs:
        subscriber = zs.declare_subscriber(f"semshare/{args.rig}/labels/*")
        deadline = time.monotonic() + 60
        received = 0
        while received < args.count:
            if time.monotonic() > deadline:
                print(f"only {received} label maps within 60 s", file=sys.stderr)
                return 1
            sample = subscriber.try_recv()
            if sample is None:
                time.sleep(0.005)
                continue
            if str(sample.encoding) != SCHEMA:
                print(f"encoding {sample.encoding}", file=sys.stderr)
                return 1
            try:
                decoded = decode(sample.payload.to_bytes())
            except ValueError as error:
                print(f"{sample.key_expr}: {error}", file=sys.stderr)
                return 1
            if not str(sample.key_expr).endswith("/" + decoded["camera"]):
                print(f"a {decoded['camera']} map on {sample.key_expr}", file=sys.stderr)
                return 1
            print(json.dumps(decoded), flush=True)
            received += 1
    return 0


def garbage(args) -> int:
    def header(camera_id=0, width=4, height=3, magic=MAGIC):
        return HEADER.pack(magic, 2, 1, 0, 0, 0, 0, 0, camera_id, width, height, 1, 2, 0, 0, 0)

    encoding = zenoh.Encoding(SCHEMA)
    samples = [
        ("too short", b"\x00" * 40, encoding),
        ("bad magic", header(magic=0xDEADBEEF) + bytes(12), encoding),
        ("wrong camera", header(camera_id=1) + bytes(12), encoding),
        ("payload length", header() + bytes(11), encoding),
        ("wrong encoding", header() + bytes(12), zenoh.Encoding("text/plain")),
    ]
    with session(args.connect) as zs:
        key = f"semshare/{args.rig}/labels/cam120"
        publisher = zs.declare_publisher(key)
        # Until the bridge's subscription has reached this session, a put goes nowhere.
        deadline = time.monotonic() + 30
        while not publisher.matching_status.matching:
            if time.monotonic() > deadline:
                print("no subscriber of the key within 30 s", file=sys.stderr)
                return 1
            time.sleep(0.05)
        for name, payload, sample_encoding in samples:
            publisher.put(payload, encoding=sample_encoding)
            print(name, flush=True)
            time.sleep(0.2)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["read", "garbage"])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--rig", required=True)
    parser.add_argument("--count", type=int, default=10)
    args = parser.parse_args()
    return read(args) if args.command == "read" else garbage(args)


if __name__ == "__main__":
    sys.exit(main())
