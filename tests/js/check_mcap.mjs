// Reads an MCAP with the TypeScript reader (@mcap/core, indexed; zstd through @foxglove/wasm-zstd),
// as Foxglove does, and prints a JSON summary on stdout: per topic the message encoding, schema
// name/encoding, count, and the first message JSON-decoded. Independent of the Python `mcap`
// library that wrote the file. Usage: node check_mcap.mjs FILE.mcap   (NODE_PATH: node_modules dir)
import { createRequire } from "node:module";
import { open } from "node:fs/promises";
import path from "node:path";

const require = createRequire(path.join(process.env.NODE_PATH || process.cwd(), "noop.js"));
const { McapIndexedReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

const file = await open(process.argv[2], "r");
const size = (await file.stat()).size;
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await file.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
await zstd.isLoaded;
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => zstd.decompress(data, Number(size)) },
});
const topics = {};
for (const [id, ch] of reader.channelsById) {
  const sc = reader.schemasById.get(ch.schemaId);
  let schema = null;
  if (sc && sc.encoding === "jsonschema") schema = JSON.parse(new TextDecoder().decode(sc.data));
  topics[id] = { topic: ch.topic, messageEncoding: ch.messageEncoding, schemaName: sc?.name,
                 schemaEncoding: sc?.encoding, schema, count: 0, first: null, last: null };
}
const dec = new TextDecoder();
for await (const m of reader.readMessages()) {
  const t = topics[m.channelId];
  t.count += 1;
  const value = t.messageEncoding === "json" ? JSON.parse(dec.decode(m.data)) : null;
  if (t.first === null) t.first = { logTime: m.logTime.toString(), publishTime: m.publishTime.toString(), value };
  t.last = { logTime: m.logTime.toString(), value };
}
await file.close();
process.stdout.write(JSON.stringify({ profile: reader.header.profile, library: reader.header.library,
                                      messageCount: reader.statistics?.messageCount?.toString(),
                                      topics: Object.values(topics) }));
