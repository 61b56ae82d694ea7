// A Foxglove WebSocket client for tests/test_live.py, built on the protocol's own client library
// (@foxglove/ws-protocol) and protobufjs, as the Foxglove app decodes: it connects to URL, subscribes to
// every channel advertised, decodes each message with the schema its channel advertised (a protobuf
// FileDescriptorSet, or JSON), and after SECONDS prints one JSON line: the channels advertised and, per
// topic, how many messages were decoded and the first one decoded.
//
//   node client.js ws://127.0.0.1:8765 5
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { WebSocket } = require("ws");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

// listens for at most `seconds`; with `until` (a topic's ending), reports 2 s after a first message on it
const [url, seconds, until] = [process.argv[2], Number(process.argv[3] || 5), process.argv[4]];
// foxglove-sdk's server speaks foxglove.sdk.v1; the library's client offers foxglove.websocket.v1
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });
const channels = new Map(); // channel id -> { topic, schemaName, encoding, decode }
const subscriptions = new Map(); // subscription id -> channel id
const decoded = {}; // topic -> { count, first }
const errors = [];

function decoderFor(ch) {
  if (ch.encoding === "json") {
    return (data) => JSON.parse(Buffer.from(data.buffer, data.byteOffset, data.byteLength).toString("utf8"));
  }
  if (ch.encoding === "protobuf" && ch.schemaEncoding === "protobuf") {
    const fds = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
    const type = protobuf.Root.fromDescriptor(fds).lookupType(ch.schemaName);
    // the library hands each message as a DataView; protobufjs reads a Uint8Array
    return (data) => type.toObject(type.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength)),
                                   { longs: String, bytes: String, defaults: false });
  }
  return null;
}

client.on("serverInfo", (info) => {
  decoded["(server)"] = { count: 1, first: { name: info.name, capabilities: info.capabilities } };
});
client.on("advertise", (list) => {
  for (const ch of list) {
    try {
      channels.set(ch.id, { topic: ch.topic, schemaName: ch.schemaName, encoding: ch.encoding, decode: decoderFor(ch) });
    } catch (err) {
      errors.push(`${ch.topic}: schema ${ch.schemaName}: ${err.message}`);
      continue;
    }
    subscriptions.set(client.subscribe(ch.id), ch.id);
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const ch = channels.get(subscriptions.get(subscriptionId));
  if (!ch || !ch.decode) return;
  const entry = (decoded[ch.topic] ??= { count: 0, first: null });
  try {
    const msg = ch.decode(data);
    entry.count += 1;
    entry.first ??= msg;
    if (until && ch.topic.endsWith(until) && !finishing) {
      finishing = true;
      clearTimeout(deadline);
      setTimeout(finish, 2000);
    }
  } catch (err) {
    if (errors.length < 50) errors.push(`${ch.topic}: ${err.message}`);
  }
});
client.on("error", (err) => errors.push(String(err && err.message ? err.message : err)));

let finishing = false;
function finish() {
  const advertised = [...channels.values()].map(({ topic, schemaName, encoding }) => ({ topic, schemaName, encoding }));
  ws.close();
  // exit only once the line is out: a pipe takes 64 KiB at a time and process.exit would cut the rest
  process.stdout.write(JSON.stringify({ advertised, decoded, errors }) + "\n", () => process.exit(0));
}
const deadline = setTimeout(finish, seconds * 1000);
