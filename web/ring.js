// Fixed-capacity ring buffers: trails and plot series never grow, so a dashboard left open for
// a whole flight day keeps a flat memory profile.

/** A ring of fixed-width records of float64 (e.g. [t, value] or [x, y, z, t]). */
export class Ring {
  /** @param {number} capacity records kept; @param {number} width numbers per record */
  constructor(capacity, width = 2) {
    this.capacity = capacity;
    this.width = width;
    this.data = new Float64Array(capacity * width);
    this.start = 0;
    this.length = 0;
  }

  /** Append one record (the oldest is overwritten when full). */
  push(...values) {
    const slot = (this.start + this.length) % this.capacity;
    const base = slot * this.width;
    for (let k = 0; k < this.width; k++) this.data[base + k] = values[k] ?? NaN;
    if (this.length < this.capacity) this.length++;
    else this.start = (this.start + 1) % this.capacity;
  }

  /** Field k of the i-th oldest record. */
  get(i, k = 0) {
    return this.data[((this.start + i) % this.capacity) * this.width + k];
  }

  last(k = 0) {
    return this.length ? this.get(this.length - 1, k) : NaN;
  }

  clear() {
    this.start = 0;
    this.length = 0;
  }
}
