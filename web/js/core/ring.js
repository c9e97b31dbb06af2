// Ring buffers of decimated samples (one per stream), in typed arrays.
//
// Every sample is written twice, at i and i + capacity ("mirrored" ring), so the newest n
// samples (n <= capacity) are always one contiguous subarray: plots get zero-copy views.

export class BucketRing {
  /**
   * @param {string[]} names signal names; each gets a Float32Array of bucket minima and maxima
   * @param {number} capacity buckets kept (oldest dropped)
   */
  constructor(names, capacity) {
    this.names = names.slice();
    this.capacity = capacity;
    this.t = new Float64Array(2 * capacity);   // loop time t_s of each bucket's first record
    this.min = {};
    this.max = {};
    for (const n of names) {
      this.min[n] = new Float32Array(2 * capacity);
      this.max[n] = new Float32Array(2 * capacity);
    }
    this.head = 0;     // next write slot in [0, capacity)
    this.length = 0;   // valid buckets, <= capacity
    this.version = 0;  // bumped on every push (redraw only when it changed)
  }

  clear() {
    this.head = 0;
    this.length = 0;
    this.version++;
  }

  /** Append one decoded frame (see stream.js decodeFrame). Signals not in the frame get NaN. */
  pushFrame(frame) {
    const cap = this.capacity;
    const B = frame.buckets;
    if (B === 0) return;
    // a loop restart (t going backwards) starts a new trace
    if (this.length > 0 && frame.t[0] < this.lastTime()) this.clear();
    const start = B > cap ? B - cap : 0;
    for (let b = start; b < B; b++) {
      const i = this.head;
      const j = i + cap;
      this.t[i] = this.t[j] = frame.t[b];
      for (const n of this.names) {
        const s = frame.index[n];
        const lo = s === undefined ? NaN : frame.min[s][b];
        const hi = s === undefined ? NaN : frame.max[s][b];
        this.min[n][i] = this.min[n][j] = lo;
        this.max[n][i] = this.max[n][j] = hi;
      }
      this.head = (i + 1) % cap;
      if (this.length < cap) this.length++;
    }
    this.version++;
  }

  lastTime() {
    if (this.length === 0) return NaN;
    return this.t[(this.head - 1 + this.capacity) % this.capacity];
  }

  /** Offset (into the mirrored arrays) and count of the newest `n` buckets. */
  span(n = this.length) {
    n = Math.min(n, this.length);
    const cap = this.capacity;
    // newest bucket is at head-1; the contiguous run ending there lives in [head+cap-n, head+cap)
    const end = this.head + cap;
    return { from: end - n, to: end };
  }

  /** Number of newest buckets whose time is >= tMin (binary search on the contiguous view). */
  countSince(tMin) {
    const { from, to } = this.span();
    let lo = from;
    let hi = to;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.t[mid] < tMin) lo = mid + 1; else hi = mid;
    }
    return to - lo;
  }
}
