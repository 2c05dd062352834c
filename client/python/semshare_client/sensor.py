"""The sensor side: publish frame pairs of packed 8-bit RGB images into the frames service."""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from typing import Any

import iceoryx2 as iox2
import numpy as np
import numpy.typing as npt

from .ipc import create_node, open_byte_slice_service, open_event_service
from .proto import (
    FRAME_PAIR_MAGIC,
    FRAME_PAIR_VERSION,
    FRAMES_EVENT,
    FRAMES_SERVICE,
    IMAGE_ALIGNMENT,
    MAX_IMAGE_DIMENSION,
    CameraFrame,
    CameraId,
    FramePairHeader,
    PixelFormat,
    WakeEvent,
    frames_event_service_name,
    frames_service_name,
)


@dataclass(frozen=True)
class PublishedPair:
    """What :meth:`Sensor.publish` sent."""

    #: The pair's sequence number.
    sequence: int
    #: The capture timestamps written into the header (CAM-120, CAM-60), ns of CLOCK_MONOTONIC.
    capture_timestamps_ns: tuple[int, int]
    #: Subscribers the sample was delivered to; 0 when no daemon is listening.
    delivered_to: int


@dataclass(frozen=True)
class _Layout:
    """Where each packed RGB image lies in the payload: CAM-120 at 0, CAM-60 at the next
    64-byte boundary."""

    sizes: tuple[tuple[int, int], tuple[int, int]]
    offsets: tuple[int, int]
    lengths: tuple[int, int]
    payload_len: int

    @staticmethod
    def of(cam120: tuple[int, int], cam60: tuple[int, int]) -> _Layout:
        for camera, (width, height) in zip(CameraId, (cam120, cam60), strict=True):
            if not (1 <= width <= MAX_IMAGE_DIMENSION and 1 <= height <= MAX_IMAGE_DIMENSION):
                raise ValueError(
                    f"{camera.service_part} is {width}x{height}; "
                    f"width and height must be in 1..={MAX_IMAGE_DIMENSION}"
                )
        lengths = (3 * cam120[0] * cam120[1], 3 * cam60[0] * cam60[1])
        cam60_offset = -(-lengths[0] // IMAGE_ALIGNMENT) * IMAGE_ALIGNMENT
        return _Layout((cam120, cam60), (0, cam60_offset), lengths, cam60_offset + lengths[1])


class Sensor:
    """A sensor driver's connection to ``semshare/<rig>/frames`` and its event.

    Every pair has the geometry given here: packed 8-bit RGB (``RGB3``, ``row_stride`` =
    ``3·width``) of ``cam120`` and ``cam60`` (width, height), which must equal the daemon's
    rig configuration or the daemon rejects the pair. Sequence numbers start at 1.
    """

    def __init__(
        self,
        prefix: str,
        rig: str,
        cam120: tuple[int, int],
        cam60: tuple[int, int],
        calibration_id: int = 0,
    ) -> None:
        """Opens (or creates) the frames service and its event with the contract's settings
        under the shared-memory prefix ``prefix``, and a publisher sized for one pair."""
        self._layout = _Layout.of(cam120, cam60)
        self._calibration_id = calibration_id
        self._next_sequence = 1
        self._node = create_node(prefix, "semshare-py-sensor")
        frames = open_byte_slice_service(
            self._node, frames_service_name(rig), FramePairHeader, FRAMES_SERVICE
        )
        self._publisher = (
            frames.publisher_builder()
            .initial_max_slice_len(self._layout.payload_len)
            .allocation_strategy(iox2.AllocationStrategy.Static)
            .max_loaned_samples(FRAMES_SERVICE.publisher_max_loaned_samples)
            .create()
        )
        event = open_event_service(self._node, frames_event_service_name(rig), FRAMES_EVENT)
        self._notifier = (
            event.notifier_builder()
            .default_event_id(iox2.EventId.new(WakeEvent.FRAME_PAIR_PUBLISHED))
            .create()
        )

    @property
    def payload_len(self) -> int:
        """Bytes of every frame pair payload."""
        return self._layout.payload_len

    @property
    def next_sequence(self) -> int:
        """The sequence number the next published pair gets."""
        return self._next_sequence

    def publish(
        self,
        cam120: npt.NDArray[np.uint8],
        cam60: npt.NDArray[np.uint8],
        capture_timestamps_ns: tuple[int, int] | None = None,
    ) -> PublishedPair:
        """Loans a sample, copies both ``(height, width, 3)`` uint8 RGB images into it, fills
        the header (capture timestamps: the given ones or the time of the loan), sends it and
        notifies the frames event with id 1, which wakes the daemon.

        Raises ``ValueError`` for an image of the wrong shape or type (nothing is sent),
        iceoryx2's ``LoanError`` / ``SendError`` / ``NotifierNotifyError`` when those fail.
        """
        images = (cam120, cam60)
        for camera, image, (width, height) in zip(
            CameraId, images, self._layout.sizes, strict=True
        ):
            if image.dtype != np.uint8 or image.shape != (height, width, 3):
                raise ValueError(
                    f"the {camera.service_part} image is {image.dtype} {image.shape}, "
                    f"expected uint8 ({height}, {width}, 3)"
                )
        loan_ns = time.monotonic_ns()
        stamps = capture_timestamps_ns or (loan_ns, loan_ns)
        layout = self._layout
        sample = self._publisher.loan_slice_uninit(layout.payload_len)
        payload = np.ctypeslib.as_array(
            (ctypes.c_uint8 * layout.payload_len).from_address(sample.payload_ptr)
        )
        # The payload is tiled as [CAM-120 image][zeroed alignment gap][CAM-60 image].
        payload[layout.lengths[0] : layout.offsets[1]] = 0
        for camera, image in zip(CameraId, images, strict=True):
            start = layout.offsets[camera]
            payload[start : start + layout.lengths[camera]] = image.reshape(-1)
        header = self._header(self._next_sequence, stamps)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        del payload
        delivered_to = sample.assume_init().send()
        sequence = self._next_sequence
        self._next_sequence += 1
        self._notifier.notify()
        return PublishedPair(sequence, (stamps[0], stamps[1]), delivered_to)

    def _header(self, sequence: int, stamps: tuple[int, int]) -> FramePairHeader:
        cameras = (CameraFrame * 2)(
            *(
                CameraFrame(
                    capture_timestamp_ns=stamps[camera],
                    image_offset=self._layout.offsets[camera],
                    width=width,
                    height=height,
                    row_stride=3 * width,
                    pixel_format=PixelFormat.RGB3,
                )
                for camera, (width, height) in zip(CameraId, self._layout.sizes, strict=True)
            )
        )
        return FramePairHeader(
            magic=FRAME_PAIR_MAGIC,
            version=FRAME_PAIR_VERSION,
            sequence=sequence,
            calibration_id=self._calibration_id,
            cameras=cameras,
        )

    def node(self) -> Any:
        """The iceoryx2 node."""
        return self._node
