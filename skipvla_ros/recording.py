"""Episode records on disk: an MCAP rosbag2 of serialized (CDR) messages, written with ``rosbags``, and a
summary JSON beside it, both written so that a fault never loses the record.

- :class:`EpisodeBag`: a rosbag2 folder (``metadata.yaml`` + ``<name>.mcap``, zstd-compressed chunks).
  ``flush()`` puts everything written so far on disk as complete MCAP chunks (rosbags keeps the open chunk
  in memory until it reaches 1 MiB and has no public flush, so this closes the chunk early), so a killed
  process loses at most what came after the last flush.
- :func:`repair`: the bag of a killed writer (no ``metadata.yaml``, no MCAP summary or footer) made
  readable again: its complete records are kept, the rest cut, and the bag rewritten with an index;
  :func:`message_counts` then says what it kept.
- :func:`write_json`: a file replaced atomically (a reader never sees half of it).

Readers: ``rosbags.rosbag2.Reader`` or ``rosbags.highlevel.AnyReader`` (deserialize with the typestore
:data:`TYPESTORE`), ``ros2 bag info/play`` on a ROS install.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path

import yaml
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_DATA_END = 0x02, 0x0F


def msgtype_name(msg_class) -> str:
    """``sensor_msgs.msg.JointState`` -> ``sensor_msgs/msg/JointState`` (the name a bag stores)."""
    return f"{msg_class.__module__.split('.')[0]}/msg/{msg_class.__name__}"


class EpisodeBag:
    """One rosbag2 folder (MCAP). ``write(topic, msgtype, cdr_bytes, t_ns)``; ``flush()``; ``close()``."""

    def __init__(self, path: str | Path, compress: bool = True):
        self.path = Path(path)
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.connections: dict[str, object] = {}
        self.counts: Counter = Counter()
        self.closed = False

    def write(self, topic: str, msgtype: str, data: bytes, t_ns: int) -> None:
        connection = self.connections.get(topic)
        if connection is None:
            connection = self.writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            self.connections[topic] = connection
        self.writer.write(connection, int(t_ns), data)
        self.counts[topic] += 1

    def flush(self) -> None:
        """Everything written so far on disk as complete MCAP chunks (see the module docstring)."""
        storage = self.writer.storage
        if storage is None:
            return
        if storage.chunk.msgs:
            storage.close_chunk()
        storage.bio.flush()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.writer.close()


def is_complete(path: str | Path) -> bool:
    return (Path(path) / "metadata.yaml").is_file()


def _complete_records_end(data: bytes) -> int:
    """Offset just past the last complete top-level MCAP record (after the magic and before any footer)."""
    end = offset = len(_MAGIC)
    while offset + 9 <= len(data):
        op = data[offset]
        size = int.from_bytes(data[offset + 1:offset + 9], "little")
        nxt = offset + 9 + size
        if nxt > len(data) or op in (_OP_FOOTER, _OP_DATA_END):
            break
        end = offset = nxt
    return end


def repair(path: str | Path) -> Path:
    """Make the bag folder of a killed writer readable (in place); returns the folder. A complete bag is
    left as it is. Raises ValueError when there is no MCAP file with a valid start in it."""
    path = Path(path)
    if is_complete(path):
        return path
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise ValueError(f"{path}: no .mcap file")
    mcap = files[0]
    data = mcap.read_bytes()
    if not data.startswith(_MAGIC):
        raise ValueError(f"{mcap}: not an MCAP file")
    end = _complete_records_end(data)
    # Rewrite it as a bag of the same folder name elsewhere (rosbags names the MCAP file after the folder),
    # then move its files in: the summary and other files of the folder stay.
    work = path.parent / f".{path.name}.repair"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    rebuilt = work / path.name
    bag = EpisodeBag(rebuilt)
    try:
        # No complete record (killed before its first flush, the header still in its buffer): an empty bag.
        if end > len(_MAGIC):
            _copy_complete_records(mcap, data[:end], bag)
    finally:
        bag.close()
    # Each file replaces its namesake atomically, metadata.yaml (what marks the bag complete) last: killed
    # on the way, the folder holds the old MCAP or the rebuilt one, never neither, and is repaired again.
    moved = sorted(rebuilt.iterdir(), key=lambda f: f.name == "metadata.yaml")
    for f in moved:
        f.replace(path / f.name)
    if mcap.name not in {f.name for f in moved}:
        mcap.unlink()
    shutil.rmtree(work)
    return path


def message_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic of a complete bag, from its ``metadata.yaml``."""
    info = yaml.safe_load((Path(path) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: int(t["message_count"]) for t in info["topics_with_message_count"]}
    return dict(sorted(counts.items()))


def _copy_complete_records(mcap: Path, complete: bytes, bag: EpisodeBag) -> None:
    """The messages of ``complete`` (an MCAP file's bytes up to its last complete record) written to ``bag``."""
    # Ended as a file: DataEnd, a footer without a summary (readers then scan the records), the magic.
    tail = bytes([_OP_DATA_END]) + (4).to_bytes(8, "little") + (0).to_bytes(4, "little")
    tail += bytes([_OP_FOOTER]) + (20).to_bytes(8, "little") + bytes(20) + _MAGIC
    scanned = mcap.with_suffix(".scan")
    scanned.write_bytes(complete + tail)
    try:
        reader = McapReader(scanned)
        reader.open()
        try:
            for connection, t_ns, raw in reader.messages(reader.connections):
                bag.write(connection.topic, connection.msgtype, raw, t_ns)
        finally:
            reader.close()
    finally:
        scanned.unlink()


def write_json(path: str | Path, data: dict) -> None:
    """Write ``data`` as JSON, replacing the file atomically."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)
