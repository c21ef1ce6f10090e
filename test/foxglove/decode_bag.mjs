// Decodes every message of MCAP files with Foxglove's TypeScript stack, as the Foxglove app does for a
// ROS 2 bag: @mcap/core's indexed reader (zstd / lz4 chunks), @foxglove/rosmsg parse(schema, {ros2: true}),
// @foxglove/rosmsg2-serialization MessageReader. Used by test/test_foxglove.py.
//
//   node decode_bag.mjs MODULES_DIR FILE.mcap...
//
// MODULES_DIR holds the node_modules that `npm ci` installed from this folder's package-lock.json.
// stdout: one JSON line per message {file, topic, schema, log_time, publish_time, sequence, message}
// (64-bit integers as decimal strings, typed arrays as lists), then {"summary": {messages, errors}};
// errors maps "schema: error" to the number of messages it failed. Exit status 1 if any message failed.
import { open } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [modulesDir, ...files] = process.argv.slice(2);
if (!modulesDir || files.length === 0) {
  console.error("usage: node decode_bag.mjs MODULES_DIR FILE.mcap...");
  process.exit(2);
}
const require = createRequire(path.join(path.resolve(modulesDir), "package.json"));
const { McapIndexedReader } = require("@mcap/core");
const { parse } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");
const zstd = require("@foxglove/wasm-zstd");
const lz4 = require("@foxglove/wasm-lz4");

await Promise.all([zstd.isLoaded, lz4.isLoaded]);
const decompressHandlers = {
  zstd: (buffer, size) => zstd.decompress(buffer, Number(size)),
  lz4: (buffer, size) => lz4(buffer, Number(size)),
};

// JSON cannot hold BigInt, and typed arrays would serialize as {"0": ..., "1": ...}.
function toJson(_key, value) {
  if (typeof value === "bigint") return value.toString();
  if (ArrayBuffer.isView(value)) return Array.from(value);
  return value;
}

const errors = {};
let decoded = 0;
for (const file of files) {
  const handle = await open(file, "r");
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const readers = new Map(); // schema id -> MessageReader, or the Error its definition raised
  for (const schema of reader.schemasById.values()) {
    try {
      if (schema.encoding !== "ros2msg") throw new Error(`schema encoding ${schema.encoding}, not ros2msg`);
      const definition = parse(new TextDecoder().decode(schema.data), { ros2: true });
      readers.set(schema.id, new MessageReader(definition));
    } catch (error) {
      readers.set(schema.id, error);
    }
  }
  for await (const record of reader.readMessages()) {
    const channel = reader.channelsById.get(record.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    let message;
    try {
      const messageReader = readers.get(channel.schemaId);
      if (messageReader instanceof Error) throw messageReader;
      message = messageReader.readMessage(record.data);
    } catch (error) {
      const key = `${schema.name}: ${error.message}`;
      errors[key] = (errors[key] ?? 0) + 1;
      continue;
    }
    decoded += 1;
    process.stdout.write(JSON.stringify({
      file, topic: channel.topic, schema: schema.name, log_time: record.logTime,
      publish_time: record.publishTime, sequence: record.sequence, message,
    }, toJson) + "\n");
  }
  await handle.close();
}
process.stdout.write(JSON.stringify({ summary: { messages: decoded, errors } }) + "\n");
process.exitCode = Object.keys(errors).length ? 1 : 0;
