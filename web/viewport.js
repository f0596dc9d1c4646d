// World <-> screen mapping for the top-down map: north up, east right, metres.

export class Viewport {
  constructor() {
    this.cn = 0;       // world north at the canvas centre
    this.ce = 0;       // world east at the canvas centre
    this.scale = 8;    // pixels per metre
    this.width = 1;
    this.height = 1;
  }

  /** World (north x, east y) -> screen [sx, sy] in CSS pixels. */
  toScreen(x, y) {
    return [this.width / 2 + (y - this.ce) * this.scale, this.height / 2 - (x - this.cn) * this.scale];
  }

  /** Screen CSS pixels -> world [north x, east y]. */
  toWorld(sx, sy) {
    return [this.cn - (sy - this.height / 2) / this.scale, this.ce + (sx - this.width / 2) / this.scale];
  }

  /** Zoom by `factor` keeping the world point under (sx, sy) fixed. */
  zoomAt(sx, sy, factor) {
    const [x, y] = this.toWorld(sx, sy);
    this.scale = Math.min(2000, Math.max(0.05, this.scale * factor));
    const [x2, y2] = this.toWorld(sx, sy);
    this.cn += x - x2;
    this.ce += y - y2;
  }

  panBy(dsx, dsy) {
    this.ce -= dsx / this.scale;
    this.cn += dsy / this.scale;
  }

  /** Show the box [xmin, xmax] × [ymin, ymax] (north, east) with a margin in pixels. */
  fit(xmin, xmax, ymin, ymax, marginPx = 30) {
    const spanN = Math.max(xmax - xmin, 4);
    const spanE = Math.max(ymax - ymin, 4);
    const w = Math.max(this.width - 2 * marginPx, 40);
    const h = Math.max(this.height - 2 * marginPx, 40);
    this.scale = Math.min(w / spanE, h / spanN);
    this.cn = (xmin + xmax) / 2;
    this.ce = (ymin + ymax) / 2;
  }
}
