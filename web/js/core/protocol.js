// The contract with the server that the browser must know by heart: the binary stream-frame
// header and the signals the stream computes itself.  No imports and no DOM, so that
// tests/web/test_web_protocol.py can evaluate this file in node and hold it equal to the
// server's definition (server/protocol/frames.py: STREAM_MAGIC, STREAM_HEADER).
// Layout documented in docs/api.md "Live stream".

/** Header of every binary frame of WebSocket /ws/stream: little-endian, fixed size. */
export const FRAME_HEADER = Object.freeze([
  Object.freeze({ name: "magic", offset: 0, type: "u32" }),             // "SLB1", see FRAME_MAGIC
  Object.freeze({ name: "n_signals", offset: 4, type: "u32" }),         // S, in the order subscribed
  Object.freeze({ name: "n_buckets", offset: 8, type: "u32" }),         // B
  Object.freeze({ name: "ticks_per_bucket", offset: 12, type: "u32" }),
  Object.freeze({ name: "seq_last", offset: 16, type: "u64" }),         // seq of the frame's last record
  Object.freeze({ name: "lost", offset: 24, type: "u64" }),             // records skipped since the last frame
]);
export const FRAME_LITTLE_ENDIAN = true;
/** Bytes of each header type. */
export const TYPE_BYTES = Object.freeze({ u32: 4, u64: 8 });
export const FRAME_HEADER_BYTES = Math.max(...FRAME_HEADER.map((f) => f.offset + TYPE_BYTES[f.type]));
/** The magic bytes "SLB1" read as a little-endian u32. */
export const FRAME_MAGIC = 0x31424c53;

/** Read the header fields of one frame into {magic, n_signals, ...} (u64 as Number). */
export function readHeader(dv) {
  if (dv.byteLength < FRAME_HEADER_BYTES) throw new Error(`short frame header: ${dv.byteLength} < ${FRAME_HEADER_BYTES} bytes`);
  const out = {};
  for (const f of FRAME_HEADER) {
    out[f.name] = f.type === "u64"
      ? Number(dv.getBigUint64(f.offset, FRAME_LITTLE_ENDIAN))
      : dv.getUint32(f.offset, FRAME_LITTLE_ENDIAN);
  }
  return out;
}

/** Signals the stream computes per record (server/api/stream.py Streamer.DERIVED) that GET
 * /api/signals does not list: name -> the two record fields it is the difference of.
 * Unit and meaning are taken from the server's description of those fields. */
export const STREAM_DERIVED = Object.freeze({
  e_q_rad: Object.freeze(["q_des_rad", "q_rad"]),
  e_q_true_rad: Object.freeze(["q_des_rad", "q_true_rad"]),
  e_tau_s_Nm: Object.freeze(["tau_s_des_Nm", "tau_s_Nm"]),
  e_tau_s_true_Nm: Object.freeze(["tau_s_des_Nm", "tau_s_true_Nm"]),
});

/**
 * Every signal the stream can send, from the answer of GET /api/signals
 * ([{name, unit, doc}, ...]) plus STREAM_DERIVED: a Map name -> {name, unit, doc, derived}.
 * Non-numeric record fields are listed too; the server refuses them in a subscription.
 */
export function signalCatalogue(fields) {
  const cat = new Map();
  for (const f of fields) cat.set(f.name, { name: f.name, unit: f.unit ?? "", doc: f.doc ?? "", derived: false });
  for (const [name, [a, b]] of Object.entries(STREAM_DERIVED)) {
    if (!cat.has(a) || !cat.has(b)) continue;   // the server no longer has its operands
    cat.set(name, { name, unit: cat.get(a).unit, doc: `${a} − ${b} (${cat.get(b).doc})`, derived: true });
  }
  return cat;
}
