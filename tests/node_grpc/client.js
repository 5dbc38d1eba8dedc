// A ContextFlow client written from protocol/contextflow.proto alone (@grpc/grpc-js + @grpc/proto-loader):
// Health, then one Session: metadata, set_demo, infer (seeded), a refused infer, reset, an infer with no demo.
// Usage: node client.js HOST:PORT PATH/TO/contextflow.proto [TOKEN]  -> one JSON line on stdout.
// The demo and observation are made of exact binary fractions (tests/test_grpc_node.py builds the same ones).
"use strict";
const grpc = require("@grpc/grpc-js");
const protoLoader = require("@grpc/proto-loader");

const [target, protoPath, token] = process.argv.slice(2);
const def = protoLoader.loadSync(protoPath, { keepCase: true, longs: Number, enums: String, defaults: false, oneofs: true });
const cf = grpc.loadPackageDefinition(def).contextflow.v1;
const client = new cf.ContextFlow(target, grpc.credentials.createInsecure());
const auth = new grpc.Metadata();
if (token) auth.add("authorization", `Bearer ${token}`);

function tensor(dtype, shape, typed) {
  return { dtype, shape, data: Buffer.from(typed.buffer, typed.byteOffset, typed.byteLength) };
}
function images(cam, n, h, w) {  // uint8 [n, h, w, 3] (n = 0: one image [h, w, 3])
  const count = (n || 1) * h * w * 3;
  const px = new Uint8Array(count);
  for (let i = 0; i < count; i++) px[i] = (i * 7 + cam * 13) % 256;
  return tensor("|u1", n ? [n, h, w, 3] : [h, w, 3], px);
}
function matrix(rows, cols, f) {  // float32 [rows, cols] (rows = 0: a vector [cols])
  const v = new Float32Array((rows || 1) * cols);
  for (let i = 0; i < v.length; i++) v[i] = f(i);
  return tensor("<f4", rows ? [rows, cols] : [cols], v);
}

async function main() {
  const health = await new Promise((ok, fail) => client.Health({}, (e, r) => (e ? fail(e) : ok(r))));
  const call = client.Session(auth);
  const replies = [];
  const waiting = [];
  call.on("data", (r) => (waiting.length ? waiting.shift().ok(r) : replies.push(r)));
  call.on("error", (e) => waiting.splice(0).forEach((w) => w.fail(e)));
  const next = () => new Promise((ok, fail) => (replies.length ? ok(replies.shift()) : waiting.push({ ok, fail })));
  const ask = (request) => { call.write(request); return next(); };

  const meta = (await next()).metadata;  // the first reply of every stream
  const [h, w] = meta.image_size;
  const spec = meta.demo_spec;
  const demoImages = {};
  meta.cameras.forEach((cam, c) => (demoImages[cam] = images(c, spec.frames, h, w)));
  const demo = await ask({ set_demo: { demo: {
    images: demoImages,
    state: matrix(spec.states, meta.state_dim, (i) => ((i % 17) - 8) / 8),
    actions: matrix(spec.actions, meta.action_dim, (i) => ((i % 13) - 6) / 8),
    prompt: "node says hello",
  } } });
  const obsImages = {};
  meta.cameras.forEach((cam, c) => (obsImages[cam] = images(c, 0, h, w)));
  const obs = { images: obsImages, state: matrix(0, meta.state_dim, (i) => (i - 4) / 4), seed: 3 };
  const infer = (await ask({ infer: { obs } })).infer;
  const bad = (await ask({ infer: { obs: { ...obs, state: matrix(0, 3, () => 1) } } })).error;
  const reset = (await ask({ reset: {} })).reset;
  const noDemo = (await ask({ infer: { obs } })).error;
  call.end();
  const a = infer.actions;
  const floats = new Float32Array(a.data.buffer.slice(a.data.byteOffset, a.data.byteOffset + a.data.byteLength));
  console.log(JSON.stringify({
    health: health.status, protocol: JSON.parse(meta.json).protocol, demo_id: demo.set_demo.demo_id,
    cached: Boolean(demo.set_demo.cached), dtype: a.dtype, shape: a.shape, finite: floats.every(Number.isFinite),
    actions_b64: a.data.toString("base64"), batch_size: infer.server_timing.batch_size,
    bad: [bad.code, bad.field], reset: reset.ok, no_demo: [noDemo.code, noDemo.field],
  }));
  client.close();
}

main().catch((e) => { console.error(e); process.exit(1); });
