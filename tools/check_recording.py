#!/usr/bin/env python3
"""Checks that a urs recording is readable by the robotics ecosystem from its schemas alone.

    .venv/bin/python tools/check_recording.py RECORDING.mcap [--json]

Opens the file with the Python `mcap` reader and decodes every message of every viewable channel
with nothing but the schema stored in the file:
  - protobuf channels (`foxglove.CompressedImage`, `foxglove.SceneUpdate`, ...) with
    mcap-protobuf-support's decoder, built from the channel's FileDescriptorSet; every image must
    have data and a format;
  - JSON channels (`urs.json.<Type>`, schema encoding `jsonschema`) parsed and validated against
    their JSON schema with `jsonschema`.
The canonical urs channels (message encodings `x-urs-...`) carry bincode for bit-for-bit replay:
they are counted, and each must have a JSON copy channel of its kind on a viewable topic
(except frames, whose copy is the image).

Exit status 0 when every message decodes; 1 with the failures printed otherwise; 2 on bad usage.
Prints one summary line per channel (or one JSON object with --json).
"""

import json
import sys
from collections import defaultdict

import jsonschema
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory


def check(path):
    channels = {}
    counts = defaultdict(int)
    failures = []
    proto = ProtobufDecoderFactory()
    proto_decoders = {}
    validators = {}
    images = 0
    urs_kinds = set()
    json_kinds = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            cid = channel.id
            channels[cid] = (
                channel.topic,
                schema.name if schema else None,
                schema.encoding if schema else "",
                channel.message_encoding,
            )
            counts[cid] += 1
            enc = channel.message_encoding
            where = f"{channel.topic} (message {counts[cid]})"
            if enc == "protobuf":
                if schema is None or schema.encoding != "protobuf":
                    failures.append(f"{where}: protobuf channel without a protobuf schema")
                    continue
                if cid not in proto_decoders:
                    try:
                        proto_decoders[cid] = proto.decoder_for(enc, schema)
                    except Exception as e:  # noqa: BLE001 - report any decoder failure
                        failures.append(f"{where}: no decoder from schema {schema.name}: {e}")
                        proto_decoders[cid] = None
                decoder = proto_decoders[cid]
                if decoder is None:
                    continue
                try:
                    msg = decoder(message.data)
                except Exception as e:  # noqa: BLE001
                    failures.append(f"{where}: does not decode as {schema.name}: {e}")
                    continue
                if schema.name == "foxglove.CompressedImage":
                    if not msg.data or msg.format not in ("jpeg", "png", "webp", "avif"):
                        failures.append(f"{where}: image without data or format ({msg.format!r})")
                    else:
                        images += 1
            elif enc == "json":
                if schema is None or schema.encoding != "jsonschema":
                    failures.append(f"{where}: JSON channel without a JSON schema")
                    continue
                if cid not in validators:
                    try:
                        doc = json.loads(schema.data)
                        cls = jsonschema.validators.validator_for(doc)
                        cls.check_schema(doc)
                        validators[cid] = cls(doc)
                    except Exception as e:  # noqa: BLE001
                        failures.append(f"{where}: schema {schema.name} is not a JSON schema: {e}")
                        validators[cid] = None
                v = validators[cid]
                if v is None:
                    continue
                try:
                    value = json.loads(message.data)
                except ValueError as e:
                    failures.append(f"{where}: not JSON: {e}")
                    continue
                errors = sorted(v.iter_errors(value), key=lambda e: list(e.path))
                if errors:
                    failures.append(f"{where}: breaks {schema.name}: {errors[0].message}")
                    continue
                if schema.name.startswith("urs.json."):
                    json_kinds.add(schema.name[len("urs.json."):])
            elif enc.startswith("x-urs-"):
                # A canonical urs channel (bincode, for replay), or the raw payloads that were no
                # urs message: its readable copy is on a viewable channel.
                if schema is not None and schema.name.startswith("urs."):
                    urs_kinds.add(schema.name[len("urs."):])
            else:
                failures.append(f"{where}: message encoding {enc!r} has no schema a reader can use")
    for kind in sorted(urs_kinds - {"Frame"} - json_kinds):
        failures.append(f"urs kind {kind}: recorded but no JSON copy (urs.json.{kind}) in the file")
    if "Frame" in urs_kinds and images == 0:
        failures.append("frames recorded but no foxglove.CompressedImage decoded")
    summary = {
        "file": str(path),
        "channels": [
            {
                "topic": t,
                "schema": s,
                "schema_encoding": se,
                "message_encoding": me,
                "messages": counts[cid],
            }
            for cid, (t, s, se, me) in sorted(channels.items())
        ],
        "images": images,
        "urs_kinds": sorted(urs_kinds),
        "json_kinds": sorted(json_kinds),
        "failures": failures,
    }
    return summary


def main(argv):
    args = [a for a in argv[1:] if not a.startswith("--")]
    if len(args) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    summary = check(args[0])
    if "--json" in argv:
        print(json.dumps(summary))
    else:
        for c in summary["channels"]:
            print(
                f"{c['topic']}\t{c['schema']}\t{c['schema_encoding']}/{c['message_encoding']}"
                f"\t{c['messages']}"
            )
        print(f"images decoded: {summary['images']}")
        for f in summary["failures"]:
            print(f"FAIL {f}", file=sys.stderr)
    return 1 if summary["failures"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
