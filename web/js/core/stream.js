import { session } from "./api.js";
import { FRAME_HEADER_BYTES, FRAME_MAGIC, readHeader } from "./protocol.js";

// WebSocket /ws/stream client: subscribes, decodes the SLB1 binary frames into a BucketRing,
// forwards status text frames. Reconnects with backoff. See docs/api.md "Live stream"; the
// header layout is core/protocol.js FRAME_HEADER.

/** Decode one binary frame. Returns {signals, buckets, ticksPerBucket, seq, lost, t, min, max, index}. */
export function decodeFrame(buf, signalNames) {
  const dv = new DataView(buf);
  if (buf.byteLength < FRAME_HEADER_BYTES) throw new Error("not an SLB1 frame");
  const hd = readHeader(dv);
  if (hd.magic !== FRAME_MAGIC) throw new Error("not an SLB1 frame");
  const S = hd.n_signals;
  const B = hd.n_buckets;
  const tpb = hd.ticks_per_bucket;
  const seq = hd.seq_last;
  const lost = hd.lost;
  const H = FRAME_HEADER_BYTES;
  const need = H + 8 * B + 8 * B * S;
  if (buf.byteLength < need) throw new Error(`short SLB1 frame: ${buf.byteLength} < ${need} bytes`);
  // copy (not view) so that alignment never matters; frames are small
  const t = new Float64Array(buf.slice(H, H + 8 * B));
  const min = [];
  const max = [];
  let off = H + 8 * B;
  for (let s = 0; s < S; s++) {
    min.push(new Float32Array(buf.slice(off, off + 4 * B))); off += 4 * B;
    max.push(new Float32Array(buf.slice(off, off + 4 * B))); off += 4 * B;
  }
  const index = {};
  signalNames.slice(0, S).forEach((n, i) => { index[n] = i; });
  return { signals: S, buckets: B, ticksPerBucket: tpb, seq, lost, t, min, max, index };
}

export class StreamClient {
  /**
   * @param {object} opts
   * @param {string[]} opts.signals   record fields to subscribe to
   * @param {number} opts.rateHz      frames per second asked from the server
   * @param {number} opts.bucketsPerS buckets per second of loop time
   * @param {(frame) => void} opts.onFrame
   * @param {(status) => void} opts.onStatus
   * @param {(state: string, detail?: string) => void} opts.onState  "connecting" | "open" | "closed" | "error"
   */
  constructor(opts) {
    this.opts = opts;
    this.signals = opts.signals.slice();
    this.rateHz = opts.rateHz;
    this.bucketsPerS = opts.bucketsPerS;
    this.ws = null;
    this.backoffMs = 250;
    this.stats = { frames: 0, bytes: 0, lost: 0, lastSeq: -1, ticksPerBucket: 0 };
    this.stopped = false;
  }

  url() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    // ?client= ties the control lease to this connection (released when it closes)
    return `${proto}//${location.host}${session.withQuery("/ws/stream", { client: session.client })}`;
  }

  start() {
    this.stopped = false;
    this.connect();
  }

  stop() {
    this.stopped = true;
    if (this.ws) this.ws.close();
  }

  connect() {
    this.opts.onState?.("connecting");
    const ws = new WebSocket(this.url());
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => {
      this.backoffMs = 250;
      this.sendSubscription();
      this.opts.onState?.("open");
    };
    ws.onmessage = (ev) => {
      const arrival = performance.now();
      if (typeof ev.data === "string") {
        let msg;
        try { msg = JSON.parse(ev.data); } catch { return; }
        if (msg.type === "status") this.opts.onStatus?.(msg);
        else if (msg.type === "error") this.opts.onState?.("error", msg.detail);
        return;
      }
      let frame;
      try {
        frame = decodeFrame(ev.data, this.signals);
      } catch (err) {
        this.opts.onState?.("error", String(err.message || err));
        return;
      }
      frame.arrival = arrival;
      const st = this.stats;
      st.frames++;
      st.bytes += ev.data.byteLength;
      st.lost += frame.lost;
      st.lastSeq = frame.seq;
      st.ticksPerBucket = frame.ticksPerBucket;
      this.opts.onFrame?.(frame);
    };
    ws.onclose = () => {
      this.ws = null;
      this.opts.onState?.("closed");
      if (!this.stopped) {
        setTimeout(() => this.connect(), this.backoffMs);
        this.backoffMs = Math.min(this.backoffMs * 2, 4000);
      }
    };
    ws.onerror = () => { /* onclose follows */ };
  }

  /** Change the decimation (e.g. for a new plot window); a new subscription replaces the old. */
  resubscribe({ rateHz = this.rateHz, bucketsPerS = this.bucketsPerS } = {}) {
    this.rateHz = rateHz;
    this.bucketsPerS = bucketsPerS;
    this.sendSubscription();
  }

  sendSubscription() {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    const sub = { signals: this.signals, rate_hz: this.rateHz, buckets_per_s: this.bucketsPerS };
    // the first subscription asks for the recent past too, so the plots open full
    if (!this.historySent) { sub.history_s = this.historyS ?? 10; this.historySent = true; }
    this.ws.send(JSON.stringify(sub));
  }
}
