"""Reads a `semshare record` MCAP file with the reference Python readers (PyPI `mcap`, and
`mcap-protobuf-support` for the foxglove.RawImage messages, whose classes it builds from the
schema in the file) and prints, as JSON, what a test compares with what the daemon served:
per topic the messages (sequence, size, encoding, FNV-1a of the data), the summary's channel
list and message count, and the file's metadata.

    python3 tests/python/read_mcap.py drive.mcap
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def fnv1a(data: bytes) -> str:
    h = 0xCBF29CE484222325
    for byte in data:
        h ^= byte
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def main(path: str) -> None:
    decoders = DecoderFactory()
    topics: dict = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        if summary is None:
            raise SystemExit(f"{path} has no summary (not finished)")
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        decode = {}
        for schema, channel, message in reader.iter_messages():
            entry = {"sequence": message.sequence, "log_time": message.log_time}
            if channel.message_encoding == "protobuf":
                if channel.id not in decode:
                    decode[channel.id] = decoders.decoder_for(channel.message_encoding, schema)
                image = decode[channel.id](message.data)
                if type(image).DESCRIPTOR.full_name != "foxglove.RawImage":
                    raise SystemExit(f"{channel.topic}: {type(image).DESCRIPTOR.full_name}")
                entry.update(
                    width=image.width,
                    height=image.height,
                    encoding=image.encoding,
                    step=image.step,
                    frame_id=image.frame_id,
                    timestamp_ns=image.timestamp.seconds * 1_000_000_000 + image.timestamp.nanos,
                    data_len=len(image.data),
                    fnv1a=fnv1a(image.data),
                )
            elif channel.message_encoding == "json":
                entry["json"] = json.loads(message.data)
            else:
                raise SystemExit(f"{channel.topic}: encoding {channel.message_encoding}")
            topics.setdefault(channel.topic, []).append(entry)
    channels = {
        channel.topic: {"metadata": dict(channel.metadata), "schema": summary.schemas[channel.schema_id].name}
        for channel in summary.channels.values()
    }
    json.dump(
        {
            "topics": topics,
            "channels": channels,
            "message_count": summary.statistics.message_count,
            "metadata": metadata,
        },
        sys.stdout,
    )


if __name__ == "__main__":
    main(sys.argv[1])
