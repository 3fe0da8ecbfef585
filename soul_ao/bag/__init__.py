"""Recording and offline analysis of soul_ao telemetry as rosbag2 MCAP bags (no rclpy needed).

``writer`` writes bags as ``ros2 bag record -s mcap`` does, ``repair`` rebuilds a bag whose writer was
killed (``mcap_scan`` reads a damaged MCAP file record by record), ``reader`` reads bags with rosbags,
``analysis`` computes AO figures from arrays, ``plots`` draws them, ``events`` reads the recorded
parameter changes, ``optimization`` runs the gain optimiser on a recorded run; ``cdr`` and ``schemas``
hold the message codec and the ros2msg schemas and type hashes.
"""

from __future__ import annotations

from soul_ao.bag.reader import BagInfo, FrameSeries, TopicInfo, open_bag, read_arrays
from soul_ao.bag.repair import RepairReport, repair_bag
from soul_ao.bag.writer import BagWriter, qos_profile, qos_yaml

__all__ = [
    "BagInfo",
    "BagWriter",
    "FrameSeries",
    "RepairReport",
    "TopicInfo",
    "open_bag",
    "qos_profile",
    "qos_yaml",
    "read_arrays",
    "repair_bag",
]
