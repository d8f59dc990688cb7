"""Decodes every message of an anygs2mesh MCAP recording with the standard Python MCAP
tools (PyPI mcap + mcap-protobuf-support), using only the schemas embedded in the file,
and prints one JSON summary line. Used by tests/streaming.rs."""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

counts, fields = {}, {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, proto in reader.iter_decoded_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.topic not in fields:
            fields[channel.topic] = {
                "schema": schema.name,
                "fields": sorted(fd.name for fd, _ in proto.ListFields()),
            }
            if schema.name == "foxglove.RawImage":
                fields[channel.topic]["encoding"] = proto.encoding
                fields[channel.topic]["size"] = [proto.width, proto.height]
            if schema.name == "foxglove.CameraCalibration":
                fields[channel.topic]["K"] = list(proto.K)
            if schema.name == "anygs2mesh.GaussianScene":
                fields[channel.topic]["count"] = proto.count
print(json.dumps({"counts": counts, "first": fields}))
