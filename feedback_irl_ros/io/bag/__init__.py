"""rosbag2 bags in MCAP storage, written and read without ROS.

The node records what it receives and publishes as a *real* rosbag2 bag, in
the layout ``ros2 bag record -s mcap`` (rosbag2 Jazzy, metadata version 9)
produces, so ``ros2 bag play``/``info``, Foxglove and the ``rosbags`` and
``mcap`` libraries can read it::

    <bag>/metadata.yaml          rosbag2_bagfile_information, version 9
    <bag>/<bag>_0.mcap           MCAP, profile "ros2", chunked + indexed
    <bag>/<bag>_1.mcap           ... (one file per ``max_file_bytes``)

Modules, one idea each:

* :mod:`.ros_types`: the recorded message types (schema texts, RIHS01
  hashes, CDR) from the ``rosbags`` type store; String and
  Float64MultiArray helpers;
* :mod:`.topics`: :class:`TopicInfo` and its QoS presets;
* :mod:`.metadata`: ``metadata.yaml``;
* :mod:`.writer`: :class:`BagWriter`, on the ``mcap`` library;
* :mod:`.scan`: what one ``.mcap`` file holds, damaged or not;
* :mod:`.reader`: :class:`BagReader`, the tolerant reader;
* :mod:`.reindex`: :func:`reindex` (``ros2 bag reindex``, and repair).

Crash behaviour
---------------
Closed files are complete.  The open file consists of whole chunks (each
finished by :meth:`BagWriter.flush` or when it reaches ``chunk_bytes``) and
possibly a partial one.  :class:`BagReader` reads such a file with a
non-seeking record scan up to the first incomplete or damaged record, warns,
and never raises; :func:`reindex` rewrites ``metadata.yaml`` (and, by
default, re-finishes the damaged file so every tool can read it).

Nothing here imports rclpy or ROS message packages.
"""

from __future__ import annotations

from .errors import BagError, BagWarning
from .metadata import METADATA_VERSION
from .reader import BagReader
from .reindex import reindex
from .ros_types import (
    MESSAGE_DEFINITIONS,
    TYPE_DESCRIPTION_HASHES,
    deserialize_float64_multiarray,
    deserialize_string,
    serialize_float64_multiarray,
    serialize_string,
)
from .topics import QOS_PRESETS, TopicInfo
from .writer import BagWriter

__all__ = [
    "MESSAGE_DEFINITIONS",
    "METADATA_VERSION",
    "QOS_PRESETS",
    "TYPE_DESCRIPTION_HASHES",
    "BagError",
    "BagReader",
    "BagWarning",
    "BagWriter",
    "TopicInfo",
    "deserialize_float64_multiarray",
    "deserialize_string",
    "reindex",
    "serialize_float64_multiarray",
    "serialize_string",
]
