"""The shared-memory contract of ``proto/README.md``: headers, names, settings, validation.

Every number here is the README's; ``tests/test_proto.py`` reads the README's tables and checks
the structures' sizes, offsets and the service settings against them.
"""

from __future__ import annotations

import ctypes
import enum
import re
import sys
from dataclasses import dataclass

if sys.byteorder != "little":
    raise ImportError("the semshare contract is little-endian; this machine is not")


def _magic(text: bytes) -> int:
    """Four ASCII bytes read as a little-endian u32."""
    return int.from_bytes(text, "little")


FRAME_PAIR_MAGIC = _magic(b"SSFP")
FRAME_PAIR_VERSION = 1
LABEL_MAP_MAGIC = _magic(b"SSLM")
LABEL_MAP_VERSION = 2
CLASS_TABLE_ID = 1
MAX_IMAGE_DIMENSION = 8192
#: Images start at multiples of this many bytes in a frame pair payload (the recommendation).
IMAGE_ALIGNMENT = 64


class CameraId(enum.IntEnum):
    """A camera's code, also its index in per-camera arrays."""

    CAM120 = 0
    CAM60 = 1

    @property
    def service_part(self) -> str:
        """The name used in service names: ``cam120`` or ``cam60``."""
        return "cam120" if self is CameraId.CAM120 else "cam60"


class PixelFormat(enum.IntEnum):
    """Pixel format codes (V4L2 FourCC read as a little-endian u32)."""

    RGB3 = _magic(b"RGB3")
    BGR3 = _magic(b"BGR3")
    NV12 = _magic(b"NV12")


class InferenceMode(enum.IntEnum):
    """``LabelMapHeader.mode``."""

    BASELINE = 1
    LOOSELY_COUPLED = 2
    TIGHTLY_COUPLED = 3


class WakeEvent(enum.IntEnum):
    """Event ids sent on the event services; listeners ignore ids they do not know."""

    FRAME_PAIR_PUBLISHED = 1
    LABEL_MAP_PUBLISHED = 2
    HEARTBEAT_PUBLISHED = 3
    FRAME_REJECTED = 4
    NOTIFIER_DIED = 5
    RELOAD_REQUESTED = 6


class LabelFlags(enum.IntFlag):
    """Bits of ``LabelMapHeader.flags``; other bits are to be ignored."""

    DEGRADED = 1 << 0
    SHARING_SKIPPED = 1 << 1
    STALE_INPUT = 1 << 2


class CameraFrame(ctypes.Structure):
    """One camera's image in a frame pair: ``semshare.CameraFrame.v1``, 32 bytes, align 8."""

    _fields_ = [
        ("capture_timestamp_ns", ctypes.c_uint64),
        ("image_offset", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("row_stride", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name, equal to the Rust ``#[type_name]``."""
        return "semshare.CameraFrame.v1"


class FramePairHeader(ctypes.Structure):
    """The frames service's user header: ``semshare.FramePairHeader.v1``, 88 bytes, align 8."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("calibration_id", ctypes.c_uint64),
        ("cameras", CameraFrame * 2),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name, equal to the Rust ``#[type_name]``."""
        return "semshare.FramePairHeader.v1"


class LabelMapHeader(ctypes.Structure):
    """The labels services' user header: ``semshare.LabelMapHeader.v2``, 96 bytes, align 8."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("capture_timestamp_ns", ctypes.c_uint64),
        ("receive_timestamp_ns", ctypes.c_uint64),
        ("inference_start_timestamp_ns", ctypes.c_uint64),
        ("publish_timestamp_ns", ctypes.c_uint64),
        ("model_id", ctypes.c_uint64),
        ("camera_id", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("class_table_id", ctypes.c_uint32),
        ("mode", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("branch_end_timestamp_ns", ctypes.c_uint64),
        ("join_end_timestamp_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name, equal to the Rust ``#[type_name]``."""
        return "semshare.LabelMapHeader.v2"


class RejectReason(enum.IntEnum):
    """``RejectedFrameEvent.reason``: why the daemon dropped a frame pair."""

    BAD_MAGIC = 1
    UNSUPPORTED_VERSION = 2
    CALIBRATION_MISMATCH = 3
    UNKNOWN_PIXEL_FORMAT = 4
    PIXEL_FORMAT_NOT_ACCEPTED = 5
    EMPTY_IMAGE = 6
    DIMENSION_TOO_LARGE = 7
    DIMENSION_MISMATCH = 8
    ODD_NV12_DIMENSIONS = 9
    STRIDE_TOO_SMALL = 10
    IMAGE_OUT_OF_BOUNDS = 11
    IMAGES_OVERLAP = 12
    CAPTURE_SKEW_TOO_LARGE = 13


REJECTED_FRAME_MAGIC = _magic(b"SSRJ")
#: ``RejectedFrameEvent.camera`` when the whole pair is meant.
WHOLE_PAIR = 0xFFFFFFFF


class RejectedFrameEvent(ctypes.Structure):
    """The payload of ``status/rejected``: ``semshare.RejectedFrameEvent.v1``, 48 bytes."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("reason", ctypes.c_uint32),
        ("camera", ctypes.c_uint32),
        ("value", ctypes.c_uint64),
        ("limit", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name, equal to the Rust ``#[type_name]``."""
        return "semshare.RejectedFrameEvent.v1"

    def describe(self) -> str:
        """The reason, camera, value and limit in words."""
        try:
            reason = RejectReason(self.reason).name.lower()
        except ValueError:
            reason = f"reason {self.reason}"
        camera = (
            "whole pair"
            if self.camera == WHOLE_PAIR
            else CameraId(self.camera).service_part
            if self.camera in (CameraId.CAM120, CameraId.CAM60)
            else f"camera {self.camera}"
        )
        return f"{reason} ({camera}): value {self.value:#x}, limit {self.limit:#x}"


class LabelMapInvalid(ValueError):
    """A label map header failed :func:`validate_label_map`; the message names the check."""


def validate_label_map(header: LabelMapHeader, payload_len: int) -> None:
    """The checks of ``LabelMapHeader::validate``: magic, version, camera id, ``1 ≤ width,
    height ≤ 8192``, class table, mode, and ``payload_len == width·height``.

    Raises :class:`LabelMapInvalid` at the first failed check.
    """
    if header.magic != LABEL_MAP_MAGIC:
        raise LabelMapInvalid(f"magic {header.magic:#010x}, expected {LABEL_MAP_MAGIC:#010x}")
    if header.version != LABEL_MAP_VERSION:
        raise LabelMapInvalid(f"version {header.version}, expected {LABEL_MAP_VERSION}")
    if header.camera_id not in (CameraId.CAM120, CameraId.CAM60):
        raise LabelMapInvalid(f"camera id {header.camera_id} is unknown")
    for name in ("width", "height"):
        value = getattr(header, name)
        if not 1 <= value <= MAX_IMAGE_DIMENSION:
            raise LabelMapInvalid(f"{name} {value} is not in 1..={MAX_IMAGE_DIMENSION}")
    if header.class_table_id != CLASS_TABLE_ID:
        raise LabelMapInvalid(f"class table {header.class_table_id} is unknown")
    if header.mode not in set(InferenceMode):
        raise LabelMapInvalid(f"mode {header.mode} is unknown")
    if payload_len != header.width * header.height:
        raise LabelMapInvalid(
            f"payload has {payload_len} B, {header.width}x{header.height} needs "
            f"{header.width * header.height} B"
        )


_RIG_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_rig_name(rig: str) -> str:
    """``rig`` if it is 1–64 ASCII letters, digits, ``-`` or ``_``; else ``ValueError``."""
    if not _RIG_NAME.fullmatch(rig):
        raise ValueError(f"rig name {rig!r} must be 1-64 ASCII letters, digits, '-' or '_'")
    return rig


def frames_service_name(rig: str) -> str:
    """``semshare/<rig>/frames``."""
    return f"semshare/{check_rig_name(rig)}/frames"


def frames_event_service_name(rig: str) -> str:
    """``semshare/<rig>/frames/event``."""
    return f"{frames_service_name(rig)}/event"


def labels_service_name(rig: str, camera: CameraId) -> str:
    """``semshare/<rig>/labels/<cam120|cam60>``."""
    return f"semshare/{check_rig_name(rig)}/labels/{camera.service_part}"


def labels_event_service_name(rig: str, camera: CameraId) -> str:
    """``semshare/<rig>/labels/<cam120|cam60>/event``."""
    return f"{labels_service_name(rig, camera)}/event"


def rejected_frames_service_name(rig: str) -> str:
    """``semshare/<rig>/status/rejected``."""
    return f"semshare/{check_rig_name(rig)}/status/rejected"


@dataclass(frozen=True)
class PubSubSettings:
    """A publish-subscribe service's settings (proto's ``PubSubSettings``)."""

    max_publishers: int
    max_subscribers: int
    max_nodes: int
    subscriber_max_buffer_size: int
    subscriber_max_borrowed_samples: int
    history_size: int
    enable_safe_overflow: bool
    publisher_max_loaned_samples: int


@dataclass(frozen=True)
class EventSettings:
    """An event service's settings (proto's ``EventSettings``); every event service also sets
    ``notifier_dead_event`` to :attr:`WakeEvent.NOTIFIER_DIED`."""

    max_notifiers: int
    max_listeners: int
    max_nodes: int
    event_id_max_value: int


FRAMES_SERVICE = PubSubSettings(1, 2, 4, 1, 2, 0, True, 1)
LABELS_SERVICE = PubSubSettings(1, 4, 6, 1, 1, 0, True, 1)
REJECTED_FRAMES_SERVICE = PubSubSettings(1, 8, 10, 16, 2, 0, True, 1)
FRAMES_EVENT = EventSettings(1, 2, 4, 15)
LABELS_EVENT = EventSettings(1, 4, 6, 15)
