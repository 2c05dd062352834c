"""semshare's Python client: publish frame pairs to ``semshared serve`` and receive its label
maps over iceoryx2 shared memory, following only ``proto/README.md``.

``Sensor`` publishes packed RGB pairs from numpy arrays; ``Planner`` waits for both label maps
of a pair and returns them as numpy arrays with the header's timings.
"""

from .ipc import DEFAULT_PREFIX
from .planner import (
    FramePairRejected,
    LabelMap,
    LabelMapSuperseded,
    LabelMapWrongCamera,
    LabelPair,
    Planner,
)
from .proto import CameraId, LabelMapInvalid
from .sensor import PublishedPair, Sensor
from .wait import WaitStrategy, WaitTuning

__all__ = [
    "DEFAULT_PREFIX",
    "CameraId",
    "FramePairRejected",
    "LabelMap",
    "LabelMapInvalid",
    "LabelMapSuperseded",
    "LabelMapWrongCamera",
    "LabelPair",
    "Planner",
    "PublishedPair",
    "Sensor",
    "WaitStrategy",
    "WaitTuning",
]
