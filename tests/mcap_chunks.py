"""What a repair of a cut or damaged MCAP file must give, computed independently of `repair`: the messages of every
complete, CRC-valid chunk, read with the mcap library's own stream reader."""

from __future__ import annotations

from pathlib import Path


def complete_chunk_messages(path: Path) -> dict[str, int]:
    """Messages per topic in the complete, CRC-valid chunks of a (possibly cut) MCAP file."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader, breakup_chunk

    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        try:  # a file with its summary: channel definitions even for chunks after a damaged one that defined them
            summary = make_reader(f).get_summary()
            topics = {cid: channel.topic for cid, channel in summary.channels.items()} if summary else {}
        except Exception:  # noqa: BLE001 - cut off or damaged: the chunks' own definitions only
            pass
        f.seek(0)
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception:  # noqa: BLE001 - a damaged chunk holds nothing recoverable
                        continue
                else:
                    inner = [record]
                for item in inner:
                    if isinstance(item, Channel):
                        topics[item.id] = item.topic
                    elif isinstance(item, Message) and item.channel_id in topics:
                        counts[topics[item.channel_id]] = counts.get(topics[item.channel_id], 0) + 1
        except (McapError, EOFError, ValueError):
            pass  # the cut end of the file
    return counts
