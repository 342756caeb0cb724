"""Writes one episode as one MCAP file, crash-safely.

While recording, the data goes to `<name>.mcap.recording`; `close()` writes the summary and renames it to
`<name>.mcap`. The writer finishes the open chunk and flushes the stream every `flush_interval_s`, so a process killed
with SIGKILL leaves every chunk older than that on disk (the OS keeps written pages); `adaptac-collect repair` turns such
a file into a valid episode. Neither the recording file nor the final episode ever replaces an existing file.

Not thread-safe by design: the recorder owns one writer thread that calls it (chunk compression then happens there, off
the device loops).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from adaptac_collect import __version__
from adaptac_collect.contract import schema
from adaptac_collect.errors import AdaptacError

RECORDING_SUFFIX = ".recording"
EPISODE_SUFFIX = ".mcap"


class EpisodeExistsError(AdaptacError, FileExistsError):
    pass


@dataclass(frozen=True)
class WriterConfig:
    chunk_size_bytes: int = 4 * 1024 * 1024
    flush_interval_s: float = 0.5  # bounds what a SIGKILL can lose
    compression: str = "zstd"  # zstd | lz4 | none


def _compression(name: str) -> CompressionType:
    try:
        return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]
    except KeyError:
        raise ValueError(f"unknown compression {name!r}: use zstd, lz4 or none") from None


def recording_path_for(episode_path: Path) -> Path:
    return episode_path.with_name(episode_path.name + RECORDING_SUFFIX)


class EpisodeWriter:
    def __init__(
        self,
        episode_path: str | os.PathLike,
        info: schema.EpisodeInfo,
        calibration: dict | None = None,
        robot: dict[str, str] | None = None,
        hand_model_urdf: str | None = None,
        config: WriterConfig = WriterConfig(),
    ):
        self.episode_path = Path(episode_path)
        if self.episode_path.suffix != EPISODE_SUFFIX:
            raise ValueError(f"episode files end in {EPISODE_SUFFIX}: {self.episode_path}")
        if self.episode_path.exists():
            raise EpisodeExistsError(f"{self.episode_path} exists; an episode is never overwritten — choose another name")
        self.recording_path = recording_path_for(self.episode_path)
        self.episode_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            # O_EXCL: two recorders can never share a file, and a crashed recording is never clobbered.
            fd = os.open(self.recording_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise EpisodeExistsError(
                f"{self.recording_path} exists (an interrupted recording?); run `adaptac-collect repair "
                f"{self.recording_path}` or choose another name"
            ) from None
        self._stream = os.fdopen(fd, "wb", buffering=1024 * 1024)
        self._config = config
        # data-section CRC: the metadata records (task, operator, calibration) and the header sit outside any chunk
        # CRC; without it a flipped bit there passes every check. It runs over the compressed bytes (cheap).
        self._writer = Writer(
            self._stream, chunk_size=config.chunk_size_bytes, compression=_compression(config.compression),
            enable_data_crcs=True,
        )
        self._writer.start(profile=schema.MCAP_PROFILE, library=f"adaptac {__version__}")
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._channel_types: dict[str, str] = {}  # topic -> the message type its channel's schema names
        self._sequence: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self.bytes_written = 0
        self.messages_written = 0
        self.info = info
        self._closed = False
        self._writer.add_metadata(schema.METADATA_EPISODE, info.to_record())
        if calibration is not None:
            self._writer.add_metadata(schema.METADATA_CALIBRATION, {k: json.dumps(v) for k, v in calibration.items()})
        if robot is not None:
            self._writer.add_metadata(schema.METADATA_ROBOT, robot)
        if hand_model_urdf is not None:
            self._writer.add_attachment(
                create_time=info.start_time_ns,
                log_time=info.start_time_ns,
                name=schema.ATTACHMENT_HAND_MODEL,
                media_type=schema.ATTACHMENT_HAND_MODEL_MEDIA_TYPE,
                data=hand_model_urdf.encode(),
            )
        self.flush()

    def _channel_for(self, topic: str, message) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            if message.DESCRIPTOR.full_name != self._channel_types[topic]:
                # a channel has one schema: a depth topic stays RawImage or PNG for the whole episode
                raise TypeError(f"topic {topic} already carries {self._channel_types[topic]}, not "
                                f"{message.DESCRIPTOR.full_name}")
            return channel
        allowed = [t.DESCRIPTOR.full_name for t in schema.message_types_for_topic(topic)]
        full_name = message.DESCRIPTOR.full_name  # a protobuf message or a wire.WireMessage
        if full_name not in allowed:
            raise TypeError(f"topic {topic} carries {' or '.join(allowed)}, not {full_name}")
        schema_id = self._schema_ids.get(full_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=full_name,
                encoding=SchemaEncoding.Protobuf,
                data=build_file_descriptor_set(schema.MESSAGE_TYPES[full_name]).SerializeToString(),
            )
            self._schema_ids[full_name] = schema_id
        channel = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
        )
        self._channels[topic] = channel
        self._channel_types[topic] = full_name
        return channel

    def write(self, topic: str, message, log_time_ns: int, publish_time_ns: int | None = None) -> int:
        """Write one message; returns its serialized size."""
        data = message.SerializeToString()
        self.write_serialized(topic, message, data, log_time_ns, publish_time_ns)
        return len(data)

    def write_serialized(self, topic: str, message, data: bytes, log_time_ns: int, publish_time_ns=None) -> None:
        channel = self._channel_for(topic, message)
        sequence = self._sequence.get(topic, 0)
        self._sequence[topic] = sequence + 1
        self._writer.add_message(
            channel_id=channel,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=sequence,
        )
        self.bytes_written += len(data)
        self.messages_written += 1
        if time.monotonic() - self._last_flush >= self._config.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Finish the open chunk and hand everything to the OS."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self, end_record: dict[str, str] | None = None) -> Path:
        """Write the summary, then move the recording to its final name. Returns the episode path."""
        if self._closed:
            return self.episode_path
        self._closed = True
        if end_record is not None:
            self._writer.add_metadata(schema.METADATA_EPISODE_END, end_record)
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        publish_without_overwrite(self.recording_path, self.episode_path)
        return self.episode_path

    def discard_if_empty(self) -> None:
        """Close and delete the recording file if no message was written (a device failed to start)."""
        if self._closed or self.messages_written:
            return
        self._closed = True
        self._stream.close()
        self.recording_path.unlink(missing_ok=True)

    def abort(self) -> None:
        """Stop writing but keep what is on disk as a `.recording` file for `repair` (used on fatal errors)."""
        if self._closed:
            return
        self._closed = True
        # Best effort: on a full disk the last flush and the close fail too; what already reached the disk is what
        # `repair` recovers, and the caller reports the first error, not these.
        try:
            self._writer.flush()
        except OSError:
            pass
        try:
            self._stream.close()
        except OSError:
            pass


def publish_without_overwrite(source: Path, target: Path) -> None:
    """Rename `source` to `target`, failing if `target` exists (os.rename would silently replace it)."""
    try:
        os.link(source, target)
    except FileExistsError:
        raise EpisodeExistsError(f"{target} appeared while recording; the data is kept in {source}") from None
    os.unlink(source)
