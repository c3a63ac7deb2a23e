// Reads an epneu-rt log with the libraries Foxglove itself reads MCAP with: @mcap/core's
// McapIndexedReader (summary, chunk indexes, chunk CRCs), @mcap/support's decompression,
// @foxglove/rosmsg (the ros2msg schema) and @foxglove/rosmsg2-serialization (CDR).
// Prints one JSON line: per topic the count, and for the cycle topic every field's sum, min,
// max and the first and last message. Used by scripts/check-foxglove.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";

const fh = await open(process.argv[2], "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await fh.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
const readers = new Map();
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  if (ch.messageEncoding === "cdr" && schema?.encoding === "ros2msg") {
    const defs = parse(new TextDecoder().decode(schema.data), { ros2: true });
    readers.set(id, { reader: new MessageReader(defs), fields: defs[0].definitions.map((d) => [d.name, d.type]) });
  }
}
const out = { topics: {}, chunks: reader.chunkIndexes.length, messageCount: Number(reader.statistics?.messageCount ?? -1) };
const stats = {};
let trailing = 0;
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  const ch = reader.channelsById.get(msg.channelId);
  const t = (out.topics[ch.topic] ??= { count: 0, encoding: ch.messageEncoding, schema: reader.schemasById.get(ch.schemaId)?.name });
  t.count += 1;
  const r = readers.get(msg.channelId);
  if (!r) continue;
  const m = r.reader.readMessage(msg.data);
  if (r.reader.lastReadHadTrailingBytes()) trailing += 1;
  for (const [name] of r.fields) {
    const v = Number(m[name]);
    const s = (stats[name] ??= { sum: 0, min: Infinity, max: -Infinity, nan: 0 });
    if (Number.isNaN(v)) { s.nan += 1; continue; }
    if (Number.isFinite(v)) s.sum += v;
    s.min = Math.min(s.min, v);
    s.max = Math.max(s.max, v);
  }
  t.first ??= Object.fromEntries(r.fields.map(([n]) => [n, String(m[n])]));
  t.last = Object.fromEntries(r.fields.map(([n]) => [n, String(m[n])]));
  t.fieldTypes = Object.fromEntries(r.fields);
}
out.fields = stats;
out.trailingBytes = trailing;
console.log(JSON.stringify(out, (k, v) => (v === Infinity ? "inf" : v === -Infinity ? "-inf" : v)));
await fh.close();
