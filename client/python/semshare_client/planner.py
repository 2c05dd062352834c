"""The planner side: receive both cameras' label maps of a frame pair as numpy arrays."""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass
from typing import Any

import iceoryx2 as iox2
import numpy as np
import numpy.typing as npt

from .ipc import create_node, open_byte_slice_service, open_event_service
from .proto import (
    LABELS_EVENT,
    LABELS_SERVICE,
    REJECTED_FRAMES_SERVICE,
    CameraId,
    InferenceMode,
    LabelFlags,
    LabelMapHeader,
    RejectedFrameEvent,
    labels_event_service_name,
    labels_service_name,
    rejected_frames_service_name,
    validate_label_map,
)
from .wait import ArrivalPeriod, Idle, WaitStrategy, WaitTuning

#: The longest a wait sleeps between polls of a subscriber: a daemon that sends without
#: notifying is still seen, this much later.
POLL_FALLBACK_S = 0.05


@dataclass(frozen=True)
class LabelMap:
    """One camera's validated label map, copied out of shared memory."""

    #: The header, as validated (a copy).
    header: LabelMapHeader
    #: ``(height, width)`` uint8 class indices (class table 1: 0–5).
    labels: npt.NDArray[np.uint8]
    #: When this client took the map from the service, ns of CLOCK_MONOTONIC.
    received_timestamp_ns: int

    @property
    def camera(self) -> CameraId:
        """The camera the map belongs to."""
        return CameraId(self.header.camera_id)

    @property
    def sequence(self) -> int:
        """The frame pair's sequence number."""
        return int(self.header.sequence)

    @property
    def mode(self) -> InferenceMode:
        """The mode that computed it."""
        return InferenceMode(self.header.mode)

    @property
    def flags(self) -> LabelFlags:
        """The header's flags (unknown bits kept)."""
        return LabelFlags(self.header.flags)

    def timings_ns(self) -> dict[str, int]:
        """The header's timestamps and the latencies the contract defines, in ns."""
        h = self.header
        return {
            "capture_timestamp_ns": h.capture_timestamp_ns,
            "receive_timestamp_ns": h.receive_timestamp_ns,
            "inference_start_timestamp_ns": h.inference_start_timestamp_ns,
            "branch_end_timestamp_ns": h.branch_end_timestamp_ns,
            "join_end_timestamp_ns": h.join_end_timestamp_ns,
            "publish_timestamp_ns": h.publish_timestamp_ns,
            "client_received_timestamp_ns": self.received_timestamp_ns,
            "capture_to_publish_ns": h.publish_timestamp_ns - h.capture_timestamp_ns,
            "queueing_ns": h.inference_start_timestamp_ns - h.receive_timestamp_ns,
            "inference_ns": h.publish_timestamp_ns - h.inference_start_timestamp_ns,
            "branch_ns": h.branch_end_timestamp_ns - h.inference_start_timestamp_ns,
            "join_ns": h.join_end_timestamp_ns - h.branch_end_timestamp_ns,
            "labels_write_ns": h.publish_timestamp_ns - h.join_end_timestamp_ns,
            "capture_to_received_ns": self.received_timestamp_ns - h.capture_timestamp_ns,
        }


@dataclass(frozen=True)
class LabelPair:
    """Both cameras' label maps of one frame pair."""

    cam120: LabelMap
    cam60: LabelMap

    @property
    def sequence(self) -> int:
        """The frame pair's sequence number."""
        return self.cam120.sequence


class LabelMapWrongCamera(ValueError):
    """A valid map names another camera than the service it arrived on."""


class LabelMapSuperseded(RuntimeError):
    """A newer map than the awaited sequence arrived: the awaited one was dropped (latest wins)."""


class FramePairRejected(RuntimeError):
    """The daemon rejected the awaited frame pair (reported on ``status/rejected``)."""

    def __init__(self, event: RejectedFrameEvent) -> None:
        super().__init__(f"the daemon rejected frame pair {event.sequence}: {event.describe()}")
        #: The daemon's report.
        self.event = event


class Planner:
    """A planner's connection to ``semshare/<rig>/labels/{cam120,cam60}``, their events, and
    ``status/rejected`` (so that a wait for a rejected pair fails at once with the reason).

    Latest map wins: a planner that falls behind gets the newest map of each camera. Create the
    planner before the pair it waits for is published: the labels services keep no history.
    :meth:`wait_pair` idles between polls as ``wait`` says (:class:`WaitStrategy`; the
    predictive one learns the period of frame pairs and expects a pair's second map when its
    first came).
    """

    def __init__(
        self,
        prefix: str,
        rig: str,
        wait: WaitStrategy = WaitStrategy.BLOCK,
        tuning: WaitTuning | None = None,
    ) -> None:
        """Opens (or creates) the services with the contract's settings under ``prefix``."""
        self.wait = wait
        self.tuning = tuning or WaitTuning()
        self._pairs = ArrivalPeriod()
        # Maps a timed-out wait_pair held for their partner: the next receive starts from them.
        self._held: list[LabelMap | None] = [None, None]
        self._newest: list[int | None] = [None, None]
        self._node = create_node(prefix, "semshare-py-planner")
        self._subscribers = []
        self._listeners = []
        for camera in CameraId:
            service = open_byte_slice_service(
                self._node, labels_service_name(rig, camera), LabelMapHeader, LABELS_SERVICE
            )
            self._subscribers.append(
                service.subscriber_builder()
                .buffer_size(LABELS_SERVICE.subscriber_max_buffer_size)
                .create()
            )
            event = open_event_service(
                self._node, labels_event_service_name(rig, camera), LABELS_EVENT
            )
            self._listeners.append(event.listener_builder().create())
        rejected = (
            self._node.service_builder(iox2.ServiceName.new(rejected_frames_service_name(rig)))
            .publish_subscribe(RejectedFrameEvent)
            .max_publishers(REJECTED_FRAMES_SERVICE.max_publishers)
            .max_subscribers(REJECTED_FRAMES_SERVICE.max_subscribers)
            .max_nodes(REJECTED_FRAMES_SERVICE.max_nodes)
            .subscriber_max_buffer_size(REJECTED_FRAMES_SERVICE.subscriber_max_buffer_size)
            .subscriber_max_borrowed_samples(
                REJECTED_FRAMES_SERVICE.subscriber_max_borrowed_samples
            )
            .history_size(REJECTED_FRAMES_SERVICE.history_size)
            .enable_safe_overflow(REJECTED_FRAMES_SERVICE.enable_safe_overflow)
            .open_or_create()
        )
        self._rejected = (
            rejected.subscriber_builder()
            .buffer_size(REJECTED_FRAMES_SERVICE.subscriber_max_buffer_size)
            .create()
        )

    def try_label_map(self, camera: CameraId) -> LabelMap | None:
        """The newest unreceived map of ``camera``, without waiting; ``None`` if there is none.

        Raises :class:`~semshare_client.proto.LabelMapInvalid` or :class:`LabelMapWrongCamera`
        for a malformed map (it is dropped).
        """
        held = self._held[camera]
        if held is not None:
            self._held[camera] = None
            return held
        sample = self._subscribers[camera].receive()
        if sample is None:
            return None
        try:
            received_ns = time.monotonic_ns()
            header = LabelMapHeader.from_buffer_copy(sample.user_header().contents)
            payload = sample.payload()
            validate_label_map(header, payload.len())
            if header.camera_id != camera:
                raise LabelMapWrongCamera(
                    f"a label map for {CameraId(header.camera_id).service_part} arrived on the "
                    f"{camera.service_part} labels service"
                )
            view = (ctypes.c_uint8 * payload.len()).from_address(payload.as_ptr())
            labels = np.ctypeslib.as_array(view).reshape(header.height, header.width).copy()
        finally:
            # Each labels subscriber may borrow one sample: release it before the next receive.
            sample.delete()
        self._record(camera, int(header.sequence), received_ns)
        return LabelMap(header, labels, received_ns)

    def _record(self, camera: CameraId, sequence: int, at_ns: int) -> None:
        mine = self._newest[camera]
        if mine is not None and sequence < mine:
            self._newest = [None, None]  # the sensor restarted its count
        if all(newest is None or sequence > newest for newest in self._newest):
            self._pairs.observe(at_ns)
        self._newest[camera] = sequence

    def _due_ns(self, camera: CameraId) -> int | None:
        newest = max((n for n in self._newest if n is not None), default=None)
        mine = self._newest[camera]
        if newest is not None and (mine is None or mine < newest):
            return self._pairs.last_ns
        return self._pairs.next_due_ns()

    def wait_pair(self, timeout_s: float, sequence: int | None = None) -> LabelPair | None:
        """Waits up to ``timeout_s`` for both maps of frame pair ``sequence`` (``None``: of any
        pair, the first whose two maps both arrive); ``None`` when the time ran out.

        Raises :class:`LabelMapSuperseded` when a newer map than ``sequence`` arrives,
        :class:`FramePairRejected` when the daemon reports ``sequence`` rejected, and the
        errors of :meth:`try_label_map`.
        """
        deadline = time.monotonic() + timeout_s
        idle = Idle(self.wait, self.tuning, time.monotonic_ns())
        held: list[LabelMap | None] = self._held
        self._held = [None, None]
        while True:
            if sequence is not None:
                self._raise_if_rejected(sequence)
            for camera in CameraId:
                while (received := self.try_label_map(camera)) is not None:
                    held[camera] = received
            target = sequence
            if target is None:
                target = max((m.sequence for m in held if m is not None), default=None)
            for camera in CameraId:
                current = held[camera]
                if current is None or target is None:
                    continue
                if current.sequence > target:
                    raise LabelMapSuperseded(
                        f"a {camera.service_part} map of pair {current.sequence} arrived while "
                        f"waiting for pair {target}"
                    )
                if current.sequence < target:
                    held[camera] = None
            cam120, cam60 = held
            if cam120 is not None and cam60 is not None:
                return LabelPair(cam120, cam60)
            missing = CameraId.CAM120 if cam120 is None else CameraId.CAM60
            left = deadline - time.monotonic()
            if left <= 0:
                # Kept for the next call: the partner may be one publish away.
                self._held = held
                return None
            action, block_ns = idle.step(time.monotonic_ns(), self._due_ns(missing))
            if action == "yield":
                os.sched_yield()
            elif action == "block":
                seconds = min(left, POLL_FALLBACK_S)
                if block_ns is not None:
                    # Back on time to spin: the event wait's timeout has a coarse grain, so
                    # block for whole milliseconds and sleep the rest.
                    seconds = min(seconds, block_ns / 1e9)
                    whole_ms = int(seconds * 1000) / 1000
                    if whole_ms == 0:
                        time.sleep(seconds)
                        continue
                    seconds = whole_ms
                # Any id wakes us: a label map, the daemon's death, or ids added later.
                self._listeners[missing].timed_wait(iox2.Duration.from_secs_f64(seconds))

    def _raise_if_rejected(self, sequence: int) -> None:
        while (sample := self._rejected.receive()) is not None:
            event = RejectedFrameEvent.from_buffer_copy(sample.payload().contents)
            sample.delete()
            if event.sequence == sequence:
                raise FramePairRejected(event)

    def node(self) -> Any:
        """The iceoryx2 node."""
        return self._node
