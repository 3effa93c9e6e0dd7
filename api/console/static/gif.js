/* An animated-GIF decoder with random access, so an episode's video (the API serves GIF) can
 * be scrubbed frame by frame on a <canvas>. The file is indexed once (block offsets only);
 * frames are LZW-decoded on demand, and snapshots of the composited image every K frames
 * (built in idle time) make any seek cost at most K frame decodes. */
"use strict";

const Gif = (() => {
  function parse(buf) {
    const b = new Uint8Array(buf);
    const sig = String.fromCharCode(...b.subarray(0, 6));
    if (sig !== "GIF87a" && sig !== "GIF89a") throw new Error("not a GIF file");
    const width = b[6] | (b[7] << 8), height = b[8] | (b[9] << 8), flags = b[10];
    let p = 13, gct = null;
    if (flags & 0x80) { const size = 3 * (1 << ((flags & 7) + 1)); gct = b.subarray(p, p + size); p += size; }
    const frames = [];
    let gce = { delay: 0, transparent: -1, disposal: 0 };
    const skipBlocks = () => { while (p < b.length && b[p] !== 0) p += b[p] + 1; p++; };
    while (p < b.length) {
      const block = b[p++];
      if (block === 0x3b) break;
      if (block === 0x21) {
        const label = b[p++];
        if (label === 0xf9 && b[p] >= 4) {
          const packed = b[p + 1];
          gce = { disposal: (packed >> 2) & 7, transparent: packed & 1 ? b[p + 4] : -1, delay: (b[p + 2] | (b[p + 3] << 8)) * 10 };
        }
        skipBlocks();
      } else if (block === 0x2c) {
        const x = b[p] | (b[p + 1] << 8), y = b[p + 2] | (b[p + 3] << 8);
        const w = b[p + 4] | (b[p + 5] << 8), h = b[p + 6] | (b[p + 7] << 8), packed = b[p + 8];
        p += 9;
        let ct = gct;
        if (packed & 0x80) { const size = 3 * (1 << ((packed & 7) + 1)); ct = b.subarray(p, p + size); p += size; }
        const minCode = b[p++];
        const start = p;
        skipBlocks();
        frames.push({ x, y, w, h, ct, interlaced: (packed & 0x40) !== 0, minCode, start, ...gce });
        gce = { delay: 0, transparent: -1, disposal: 0 };
      } else {
        break; // unknown block: stop at what we have
      }
    }
    return { bytes: b, width, height, frames };
  }

  function lzw(bytes, f) {
    let total = 0;
    for (let p = f.start; bytes[p]; p += bytes[p] + 1) total += bytes[p];
    const data = new Uint8Array(total);
    for (let p = f.start, o = 0; bytes[p]; p += bytes[p] + 1) { data.set(bytes.subarray(p + 1, p + 1 + bytes[p]), o); o += bytes[p]; }
    const npix = f.w * f.h, out = new Uint8Array(npix);
    const clear = 1 << f.minCode, eoi = clear + 1;
    const prefix = new Uint16Array(4096), suffix = new Uint8Array(4096), stack = new Uint8Array(4097);
    for (let i = 0; i < clear; i++) suffix[i] = i;
    let size = f.minCode + 1, mask = (1 << size) - 1, next = eoi + 1;
    let old = -1, first = 0, datum = 0, bits = 0, ip = 0, op = 0;
    while (op < npix) {
      while (bits < size && ip < data.length) { datum |= data[ip++] << bits; bits += 8; }
      if (bits < size) break;
      let code = datum & mask;
      datum >>>= size; bits -= size;
      if (code === clear) { size = f.minCode + 1; mask = (1 << size) - 1; next = eoi + 1; old = -1; continue; }
      if (code === eoi) break;
      if (old === -1) { if (code >= clear) break; out[op++] = suffix[code]; old = first = code; continue; }
      const inCode = code;
      let sp = 0;
      if (code >= next) { stack[sp++] = first; code = old; }
      while (code > eoi) { stack[sp++] = suffix[code]; code = prefix[code]; }
      first = suffix[code];
      stack[sp++] = first;
      if (next < 4096) {
        prefix[next] = old; suffix[next] = first; next++;
        if ((next & mask) === 0 && next < 4096) { size++; mask = (1 << size) - 1; }
      }
      old = inCode;
      while (sp > 0 && op < npix) out[op++] = stack[--sp];
    }
    return out;
  }

  class Player {
    constructor(buffer) {
      this.gif = parse(buffer);
      const { width, height, frames } = this.gif;
      if (!frames.length) throw new Error("the GIF has no frames");
      const perFrame = width * height * 4;
      const budget = Math.max(4, Math.floor((48 << 20) / perFrame));
      this.K = Math.max(8, Math.ceil(frames.length / budget));
      this.snapshots = new Map();
      this.view = this.blank();
      this.walker = this.blank();
    }
    get count() { return this.gif.frames.length; }
    get width() { return this.gif.width; }
    get height() { return this.gif.height; }
    get durationMs() { return this.gif.frames.reduce((s, f) => s + (f.delay || 100), 0); }
    blank() { return { index: -1, pixels: new Uint8ClampedArray(this.gif.width * this.gif.height * 4), saved: null }; }
    copy(s) { return { index: s.index, pixels: s.pixels.slice(), saved: s.saved && s.saved.slice() }; }

    /* Advance state s by one frame (dispose the shown frame, draw the next). */
    step(s) {
      const { width, frames, bytes } = this.gif;
      const px = s.pixels;
      if (s.index >= 0) {
        const prev = frames[s.index];
        if (prev.disposal === 2) {
          for (let y = prev.y; y < prev.y + prev.h; y++) px.fill(0, (y * width + prev.x) * 4, (y * width + prev.x + prev.w) * 4);
        } else if (prev.disposal === 3 && s.saved) {
          px.set(s.saved);
        }
      }
      const f = frames[s.index + 1];
      s.saved = f.disposal === 3 ? px.slice() : null;
      const idx = lzw(bytes, f), ct = f.ct, t = f.transparent;
      if (ct) {
        const rows = f.h;
        let r = 0;
        const order = f.interlaced ? interlaceOrder(rows) : null;
        for (let row = 0; row < rows; row++) {
          const y = f.y + (order ? order[row] : row);
          if (y >= this.gif.height) { r += f.w; continue; }
          let o = (y * width + f.x) * 4;
          for (let c = 0; c < f.w; c++, r++, o += 4) {
            const k = idx[r];
            if (k === t || f.x + c >= width) continue;
            px[o] = ct[k * 3]; px[o + 1] = ct[k * 3 + 1]; px[o + 2] = ct[k * 3 + 2]; px[o + 3] = 255;
          }
        }
      }
      s.index++;
      if (s.index % this.K === 0 && !this.snapshots.has(s.index)) this.snapshots.set(s.index, this.copy(s));
    }

    seek(s, i) {
      i = Math.max(0, Math.min(this.count - 1, i));
      if (i === s.index) return s;
      if (i < s.index || i - s.index > this.K) {
        const base = Math.floor(i / this.K) * this.K;
        let from = null;
        for (let k = base; k >= 0; k -= this.K) if (this.snapshots.has(k)) { from = this.snapshots.get(k); break; }
        if (from && (i < s.index || from.index > s.index)) s = this.copy(from);
        else if (i < s.index) s = this.blank();
      }
      while (s.index < i) this.step(s);
      return s;
    }

    draw(i, ctx) {
      this.view = this.seek(this.view, i);
      ctx.putImageData(new ImageData(this.view.pixels, this.width, this.height), 0, 0);
    }

    /* Build the snapshots a little at a time, when the page is idle. */
    warm() {
      const chunk = () => {
        const end = Math.min(this.count - 1, this.walker.index + this.K * 2);
        while (this.walker.index < end) this.step(this.walker);
        if (this.walker.index < this.count - 1) setTimeout(chunk, 15);
        else this.walker = null;
      };
      setTimeout(chunk, 50);
    }
  }

  function interlaceOrder(h) {
    const rows = [];
    for (const [start, stepBy] of [[0, 8], [4, 8], [2, 4], [1, 2]]) for (let y = start; y < h; y += stepBy) rows.push(y);
    return rows;
  }

  return { Player, parse };
})();
