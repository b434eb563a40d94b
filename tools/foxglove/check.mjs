// Reads urs data the way the Foxglove app does, with Foxglove's own libraries: a recording through
// @mcap/core's indexed reader (with @mcap/support's zstd/lz4 handlers), or a live `urs view`
// through @foxglove/ws-protocol's client; each protobuf channel decoded from its schema's
// FileDescriptorSet (@mcap/support's protobufFromBinaryDescriptor, protobufjs), each JSON channel
// parsed. Prints one JSON summary per topic; exits 1 if any message of a Foxglove channel
// (protobuf or JSON) fails to decode, or if no image decodes.
//
//   node tools/foxglove/check.mjs file rec.mcap
//   node tools/foxglove/check.mjs live ws://127.0.0.1:8765 [seconds]
//
// Install once: npm ci --prefix tools/foxglove (packages from the npm registry).

import { open } from "node:fs/promises";
import { createRequire } from "node:module";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";
import WebSocket from "ws";

// The package's ES build is for bundlers (extensionless imports): its CommonJS build here.
const { FoxgloveClient } = createRequire(import.meta.url)("@foxglove/ws-protocol");

const decoders = new Map();

// A decoder for one schema: protobuf from its FileDescriptorSet, JSON by parsing; null for the
// encodings Foxglove cannot decode (urs's bincode channels).
function decoderFor(name, encoding, data) {
  const key = `${encoding}:${name}`;
  if (decoders.has(key)) {
    return decoders.get(key);
  }
  let decode = null;
  if (encoding === "protobuf") {
    const root = protobufFromBinaryDescriptor(data);
    root.resolveAll();
    const type = root.lookupType(name);
    decode = (bytes) => type.toObject(type.decode(bytes), { longs: String, bytes: Buffer });
  } else if (encoding === "jsonschema" || encoding === "json") {
    const text = new TextDecoder();
    decode = (bytes) => JSON.parse(text.decode(bytes));
  }
  decoders.set(key, decode);
  return decode;
}

const topics = new Map();

function take(topic, schemaName, encoding, decode, bytes) {
  let t = topics.get(topic);
  if (!t) {
    t = { topic, schema: schemaName, encoding, messages: 0, decoded: 0, failed: 0, detail: {} };
    topics.set(topic, t);
  }
  t.messages += 1;
  if (!decode) {
    return;
  }
  try {
    const m = decode(bytes);
    if (schemaName === "foxglove.CompressedImage") {
      t.detail.formats = [...new Set([...(t.detail.formats ?? []), m.format])];
      t.detail.image_bytes = (t.detail.image_bytes ?? 0) + (m.data?.length ?? 0);
      if (!m.data || m.data.length === 0) {
        throw new Error("an image without data");
      }
    } else if (schemaName === "foxglove.SceneUpdate") {
      t.detail.entities = (t.detail.entities ?? 0) + (m.entities?.length ?? 0);
    } else if (schemaName === "foxglove.FrameTransform") {
      t.detail.child_frames = [...new Set([...(t.detail.child_frames ?? []), m.child_frame_id ?? m.childFrameId])];
    } else if (schemaName === "foxglove.Log") {
      t.detail.levels = [...new Set([...(t.detail.levels ?? []), m.level])];
    }
    t.decoded += 1;
  } catch (e) {
    t.failed += 1;
    t.detail.error ??= String(e);
  }
}

function finish() {
  let bad = 0;
  let images = 0;
  const opaque = { topics: 0, messages: 0 };
  for (const t of [...topics.values()].sort((a, b) => a.topic.localeCompare(b.topic))) {
    bad += t.failed;
    if (t.schema === "foxglove.CompressedImage") {
      images += t.decoded;
    }
    if (t.decoded === 0 && t.failed === 0) {
      // urs's own channels (bincode): Foxglove lists them but cannot decode them.
      opaque.topics += 1;
      opaque.messages += t.messages;
    } else {
      console.log(JSON.stringify(t));
    }
  }
  console.log(JSON.stringify({ not_decodable_by_foxglove: opaque }));
  console.log(JSON.stringify({ topics: topics.size, failed: bad, images_decoded: images }));
  process.exit(bad === 0 && images > 0 ? 0 : 1);
}

async function file(path) {
  const handle = await open(path, "r");
  const size = (await handle.stat()).size;
  const readable = {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      await handle.read(buf, 0, Number(length), Number(offset));
      return buf;
    },
  };
  const decompressHandlers = await loadDecompressHandlers();
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  for await (const m of reader.readMessages()) {
    const channel = reader.channelsById.get(m.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    const name = schema?.name ?? "";
    const encoding = schema?.encoding ?? channel.messageEncoding;
    const decode = schema ? decoderFor(name, encoding, schema.data) : null;
    take(channel.topic, name, channel.messageEncoding, decode, m.data);
  }
  await handle.close();
  finish();
}

function live(url, seconds) {
  const ws = new WebSocket(url, ["foxglove.sdk.v1"]);
  const client = new FoxgloveClient({ ws });
  const bySubscription = new Map();
  client.on("error", (e) => {
    console.error(`websocket error: ${e}`);
    process.exit(2);
  });
  client.on("serverInfo", (info) => console.error(`server: ${info.name}`));
  client.on("advertise", (channels) => {
    for (const c of channels) {
      const data =
        c.schemaEncoding === "protobuf"
          ? Buffer.from(c.schema, "base64")
          : Buffer.from(c.schema ?? "");
      const decode = decoderFor(c.schemaName, c.schemaEncoding ?? c.encoding, data);
      const id = client.subscribe(c.id);
      bySubscription.set(id, { topic: c.topic, schema: c.schemaName, encoding: c.encoding, decode });
    }
  });
  client.on("message", ({ subscriptionId, data }) => {
    const s = bySubscription.get(subscriptionId);
    if (s) {
      take(s.topic, s.schema, s.encoding, s.decode, new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    }
  });
  setTimeout(() => {
    ws.close();
    finish();
  }, seconds * 1000);
}

const [mode, target, seconds] = process.argv.slice(2);
if (mode === "file" && target) {
  await file(target);
} else if (mode === "live" && target) {
  live(target, Number(seconds ?? 10));
} else {
  console.error("usage: check.mjs file <rec.mcap> | live <ws://host:port> [seconds]");
  process.exit(2);
}
