// Independent MCAP reader for the tests: @mcap/core (the implementation Foxglove uses).
// Usage: node read_mcap.mjs FILE.mcap  -> prints one JSON object on stdout.
// Reads through the summary and message indexes (as Foxglove does), decodes JSON and protobuf
// messages with their schemas, and prints per-topic counts and a digest of the raw payloads so the
// Python test can compare them with what it wrote.
import { createHash } from "node:crypto";
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";

class FileReadable {
  constructor(handle) { this.handle = handle; }
  async size() { return BigInt((await this.handle.stat()).size); }
  async read(offset, size) {
    const buffer = new Uint8Array(Number(size));
    await this.handle.read(buffer, 0, buffer.length, Number(offset));
    return buffer;
  }
}

const handle = await open(process.argv[2], "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileReadable(handle),
  decompressHandlers: await loadDecompressHandlers(),
});

const decoders = new Map(); // channel id -> (bytes) => object
const channels = [];
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels.push({
    id, topic: ch.topic, encoding: ch.messageEncoding, metadata: Object.fromEntries(ch.metadata),
    schema_name: schema?.name ?? "", schema_encoding: schema?.encoding ?? "",
  });
  if (ch.messageEncoding === "json") {
    decoders.set(id, (data) => JSON.parse(new TextDecoder().decode(data)));
  } else if (ch.messageEncoding === "protobuf" && schema) {
    const type = protobufFromBinaryDescriptor(schema.data).lookupType(schema.name);
    decoders.set(id, (data) => type.toObject(type.decode(data), { longs: Number }));
  }
}

const topics = {}; // topic -> {count, digests[], first}
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  const entry = (topics[topic] ??= { count: 0, digests: [], first: null });
  entry.count += 1;
  entry.digests.push(createHash("sha256").update(msg.data).digest("hex"));
  const decode = decoders.get(msg.channelId);
  if (decode && entry.first === null) entry.first = decode(msg.data);
  else if (decode) decode(msg.data); // every message must decode, not just the first
}
for (const entry of Object.values(topics)) {
  // order-free digest: the indexed reader orders by log_time, ties may come in any order
  entry.digest = createHash("sha256").update(entry.digests.sort().join("")).digest("hex");
  delete entry.digests;
}

const metadata = [];
for await (const m of reader.readMetadata()) metadata.push({ name: m.name, metadata: Object.fromEntries(m.metadata) });

await handle.close();
console.log(JSON.stringify({
  library: reader.header.library,
  message_count: Number(reader.statistics?.messageCount ?? -1),
  chunk_count: reader.chunkIndexes.length,
  compressions: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
  channels, topics, metadata,
}));
