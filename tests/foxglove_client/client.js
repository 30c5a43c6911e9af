// A Foxglove WebSocket client on the official @foxglove/ws-protocol library (FoxgloveClient)
// over the `ws` package, for tests/test_view_clients.py. It connects `--cycles` times in a
// row to `--url`, offering the subprotocols of `--protocols` (comma-separated), subscribes to
// every channel as soon as it is advertised, stays `--hold` seconds, and prints one JSON
// object per line on stdout: open (the subprotocol the server chose), advertise (with its
// batch: 0 for those sent on connecting), status, first (a channel's first message of the
// cycle), close (messages per topic), refused (the connection failed). Times `t` are wall-clock milliseconds (Date.now()).
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

function arg(name, dflt) {
  const i = process.argv.indexOf(`--${name}`);
  return i >= 0 ? process.argv[i + 1] : dflt;
}

const url = arg("url");
const protocols = arg("protocols", FoxgloveClient.SUPPORTED_SUBPROTOCOL).split(",");
const cycles = Number(arg("cycles", "1"));
const holdMs = Number(arg("hold", "2")) * 1000;

function emit(obj) {
  process.stdout.write(JSON.stringify({ ...obj, t: Date.now() }) + "\n");
}

function cycle(n) {
  return new Promise((resolve) => {
    const ws = new WebSocket(url, protocols, { maxPayload: 0 });
    const client = new FoxgloveClient({ ws });
    const topics = new Map(); // channel id -> topic
    const bySub = new Map(); // subscription id -> topic
    const counts = {};
    let batch = 0; // advertise messages of this connection so far (0: those sent on connecting)
    let timer = null;
    let done = false;
    const finish = (ev) => {
      if (done) return;
      done = true;
      clearTimeout(timer);
      emit({ ev, cycle: n, counts });
      resolve();
    };
    client.on("open", () => {
      emit({ ev: "open", cycle: n, protocol: ws.protocol });
      timer = setTimeout(() => {
        client.close();
        finish("close");
      }, holdMs);
    });
    client.on("error", (e) => {
      emit({ ev: "refused", cycle: n, message: String(e && e.message ? e.message : e) });
      finish("failed");
    });
    client.on("close", () => finish("close"));
    client.on("advertise", (channels) => {
      for (const ch of channels) {
        topics.set(ch.id, ch.topic);
        const sub = client.subscribe(ch.id); // on receipt: what a panel does
        bySub.set(sub, ch.topic);
        emit({ ev: "advertise", cycle: n, batch, topic: ch.topic, id: ch.id });
      }
      batch += 1;
    });
    client.on("status", (s) => emit({ ev: "status", cycle: n, level: s.level, message: s.message }));
    client.on("message", (m) => {
      const topic = bySub.get(m.subscriptionId);
      if (counts[topic] === undefined) {
        counts[topic] = 0;
        emit({ ev: "first", cycle: n, topic });
      }
      counts[topic] += 1;
    });
  });
}

(async () => {
  for (let n = 0; n < cycles; n++) {
    await cycle(n);
  }
})();
