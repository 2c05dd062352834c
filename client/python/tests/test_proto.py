"""The Python structures and constants against the tables of ``proto/README.md``.

Run from the repository root: ``python3 -m unittest discover -s client/python/tests -v``.
"""

from __future__ import annotations

import ctypes
import re
import sys
import unittest
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from semshare_client import proto  # noqa: E402

README = Path(__file__).resolve().parents[3] / "proto" / "README.md"
CTYPES = {"u32": ctypes.c_uint32, "u64": ctypes.c_uint64}


def readme() -> str:
    """The contract's text."""
    return README.read_text(encoding="utf-8")


def table_after(text: str, heading: str) -> list[list[str]]:
    """The body cells of the first Markdown table at or after the line starting with
    ``heading`` (the table's header and separator rows dropped)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    if not lines[start].startswith("|"):
        start += 1
    rows: list[list[str]] = []
    for line in lines[start:]:
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            break
    return rows[2:]


def paragraph(text: str, start: str) -> str:
    """The paragraph beginning with ``start``, its lines joined by spaces."""
    lines = text.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith(start))
    end = next((i for i in range(first, len(lines)) if not lines[i].strip()), len(lines))
    return " ".join(lines[first:end])


class StructLayoutTest(unittest.TestCase):
    """Every field of every table at the README's offset, size and type; nothing else."""

    def check_struct(self, struct: type[ctypes.Structure]) -> None:
        name = struct.type_name()  # type: ignore[attr-defined]
        heading = next(line for line in readme().splitlines() if f"type name `{name}`" in line)
        size, align = re.search(r"(\d+) bytes, align (\d+)", heading).groups()  # type: ignore[union-attr]
        self.assertEqual(ctypes.sizeof(struct), int(size), name)
        self.assertEqual(ctypes.alignment(struct), int(align), name)
        rows = table_after(readme(), heading)
        covered = 0
        fields = dict((f[0], f[1]) for f in struct._fields_)
        for offset, length, kind, field, *_ in rows:
            field = field.strip("`")
            array = re.fullmatch(r"(\w+)\[(\d+)\]", field)
            if array:
                member = getattr(struct, array[1])
                element = fields[array[1]]._type_  # type: ignore[attr-defined]
                start = member.offset + int(array[2]) * ctypes.sizeof(element)
                self.assertEqual(element.__name__, kind.strip("`"), f"{name}.{field}")
                self.assertEqual(start, int(offset), f"{name}.{field}")
                self.assertEqual(ctypes.sizeof(element), int(length), f"{name}.{field}")
            elif kind.endswith("]"):
                base, count = re.fullmatch(r"(\w+)\[(\d+)\]", kind).groups()  # type: ignore[union-attr]
                member = getattr(struct, field)
                self.assertEqual(member.offset, int(offset), f"{name}.{field}")
                self.assertEqual(member.size, int(length), f"{name}.{field}")
                self.assertIs(fields[field], CTYPES[base] * int(count), f"{name}.{field}")
            else:
                member = getattr(struct, field)
                self.assertEqual(member.offset, int(offset), f"{name}.{field}")
                self.assertEqual(member.size, int(length), f"{name}.{field}")
                self.assertIs(fields[field], CTYPES[kind], f"{name}.{field}")
            covered += int(length)
        self.assertEqual(covered, ctypes.sizeof(struct), f"{name}: the table misses bytes")

    def test_camera_frame(self) -> None:
        self.check_struct(proto.CameraFrame)

    def test_frame_pair_header(self) -> None:
        self.check_struct(proto.FramePairHeader)

    def test_label_map_header(self) -> None:
        self.check_struct(proto.LabelMapHeader)

    def test_rejected_frame_event(self) -> None:
        self.check_struct(proto.RejectedFrameEvent)

    def test_magics_read_as_text(self) -> None:
        text = readme()
        for value, ascii_name in [
            (proto.FRAME_PAIR_MAGIC, "SSFP"),
            (proto.LABEL_MAP_MAGIC, "SSLM"),
            (proto.REJECTED_FRAME_MAGIC, "SSRJ"),
        ]:
            self.assertIn(f'`{value:#010x}` (`"{ascii_name}"`)'.lower(), text.lower())
            self.assertEqual(value.to_bytes(4, "little"), ascii_name.encode())


class ContractTablesTest(unittest.TestCase):
    """Codes, names and iceoryx2 settings as the README states them."""

    def test_pixel_formats(self) -> None:
        rows = table_after(readme(), "### Pixel formats")
        codes = {row[1].strip("`"): int(row[0].strip("`"), 16) for row in rows}
        self.assertEqual(codes, {f.name: f.value for f in proto.PixelFormat})

    def test_reject_reasons(self) -> None:
        rows = table_after(readme(), "### Reject reasons")
        reasons = {row[1].strip("`"): int(row[0]) for row in rows}
        self.assertEqual(reasons, {r.name.lower(): r.value for r in proto.RejectReason})

    def test_event_ids(self) -> None:
        line = paragraph(readme(), "Event ids")
        ids = [int(i) for i in re.findall(r"`(\d+)` ", line)]
        self.assertEqual(ids, [e.value for e in proto.WakeEvent])

    def test_service_names(self) -> None:
        rows = table_after(readme(), "| service name |")
        names = {row[0] for row in rows}
        rig = "<rig>"
        for name in [
            proto.frames_service_name("r"),
            proto.frames_event_service_name("r"),
            proto.labels_service_name("r", proto.CameraId.CAM120),
            proto.labels_service_name("r", proto.CameraId.CAM60),
            proto.rejected_frames_service_name("r"),
        ]:
            self.assertIn(f"`{name.replace('/r/', f'/{rig}/')}`", " ".join(names), name)
        self.assertIn(
            proto.labels_event_service_name("r", proto.CameraId.CAM60),
            "semshare/r/labels/cam60/event",
        )

    def test_publish_subscribe_settings(self) -> None:
        rows = table_after(readme(), "| setting | frames |")
        by_setting = {}
        for setting, *values in rows:
            key = re.search(r"`(\w+)`", setting)[1]  # type: ignore[index]
            by_setting[key] = values
        columns = {
            0: proto.FRAMES_SERVICE,
            1: proto.LABELS_SERVICE,
            3: proto.REJECTED_FRAMES_SERVICE,
        }
        names = {
            "max_loaned_samples": "publisher_max_loaned_samples",
        }
        for column, settings in columns.items():
            for key, values in by_setting.items():
                field = names.get(key, key)
                if not hasattr(settings, field):
                    continue
                expected = values[column]
                actual = getattr(settings, field)
                if isinstance(actual, bool):
                    self.assertEqual(str(actual).lower(), expected, f"{column}: {key}")
                else:
                    self.assertEqual(str(actual), expected, f"{column}: {key}")
        self.assertEqual(
            set(names.get(k, k) for k in by_setting)
            - {"initial_max_slice_len", "allocation_strategy"},
            set(proto.PubSubSettings.__dataclass_fields__),
        )

    def test_event_settings(self) -> None:
        line = paragraph(readme(), "Event services:")
        frames = re.search(r"`max_notifiers` (\d+), `max_listeners` (\d+), `max_nodes` (\d+)", line)
        labels = re.search(r"each labels event (\d+), (\d+), (\d+)", line)
        max_id = re.search(r"`event_id_max_value` (\d+)", line)
        for match, settings in [(frames, proto.FRAMES_EVENT), (labels, proto.LABELS_EVENT)]:
            assert match is not None and max_id is not None
            self.assertEqual(
                tuple(int(v) for v in match.groups()),
                (settings.max_notifiers, settings.max_listeners, settings.max_nodes),
            )
            self.assertEqual(int(max_id[1]), settings.event_id_max_value)


class Iceoryx2TypeNameTest(unittest.TestCase):
    """The names the iceoryx2 binding derives are the Rust side's."""

    def test_type_names(self) -> None:
        import iceoryx2 as iox2

        self.assertEqual(iox2.get_type_name(ctypes.c_uint8), "u8")
        self.assertEqual(iox2.get_type_name(proto.FramePairHeader), "semshare.FramePairHeader.v1")
        self.assertEqual(iox2.get_type_name(proto.LabelMapHeader), "semshare.LabelMapHeader.v2")


class ValidationTest(unittest.TestCase):
    """``validate_label_map`` refuses what ``LabelMapHeader::validate`` refuses."""

    def valid(self) -> proto.LabelMapHeader:
        return proto.LabelMapHeader(
            magic=proto.LABEL_MAP_MAGIC,
            version=proto.LABEL_MAP_VERSION,
            camera_id=1,
            width=4,
            height=3,
            class_table_id=proto.CLASS_TABLE_ID,
            mode=proto.InferenceMode.BASELINE,
        )

    def test_checks(self) -> None:
        proto.validate_label_map(self.valid(), 12)
        for field, value, length in [
            ("magic", 0, 12),
            ("version", 1, 12),
            ("camera_id", 2, 12),
            ("width", 0, 0),
            ("height", 8193, 4 * 8193),
            ("class_table_id", 2, 12),
            ("mode", 0, 12),
            ("mode", 4, 12),
            ("flags", 0, 11),
        ]:
            header = self.valid()
            setattr(header, field, value)
            with self.assertRaises(proto.LabelMapInvalid, msg=f"{field}={value}"):
                proto.validate_label_map(header, length)

    def test_rig_names(self) -> None:
        self.assertEqual(proto.check_rig_name("test-rig_01"), "test-rig_01")
        for bad in ["", "a" * 65, "a/b", "rig ü"]:
            with self.assertRaises(ValueError):
                proto.check_rig_name(bad)


class SensorLayoutTest(unittest.TestCase):
    """The sensor tiles a pair as the Rust ``SensorClient`` does."""

    def test_cam60_starts_at_the_next_64_byte_boundary(self) -> None:
        from semshare_client.sensor import _Layout

        layout = _Layout.of((5, 3), (4, 2))
        self.assertEqual(layout.lengths, (45, 24))
        self.assertEqual(layout.offsets, (0, 64))
        self.assertEqual(layout.payload_len, 88)
        self.assertEqual(_Layout.of((64, 1), (1, 1)).offsets, (0, 192))
        for bad in [(0, 3), (5, 0), (8193, 1)]:
            with self.assertRaises(ValueError):
                _Layout.of(bad, (4, 2))


if __name__ == "__main__":
    unittest.main()
