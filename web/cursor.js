// The map's cursor readout: fleet NED metres and, once the fleet origin is known (GET /api/fleet
// "origin"), latitude/longitude, so an operator can read a point off the map and type it into a
// mission or a .plan. The conversion is mavlink_bridge/frames.py's, line for line: WGS-84, the
// local tangent plane at the origin's altitude, inverted by Newton's method (< 1 µm).

const A = 6378137.0;                 // WGS-84 semi-major axis, m
const F = 1.0 / 298.257223563;       // WGS-84 flattening
const E2 = F * (2.0 - F);            // first eccentricity squared
const RAD = Math.PI / 180;

export class LocalTangentPlane {
  /** @param {number[]} origin [lat deg, lon deg, alt AMSL m] */
  constructor(origin) {
    [this.lat0, this.lon0, this.alt0] = origin.map(Number);
    const phi = this.lat0 * RAD;
    const lam = this.lon0 * RAD;
    this.trig = [Math.sin(phi), Math.cos(phi), Math.sin(lam), Math.cos(lam)];
    this.ecef0 = this.ecef(this.lat0, this.lon0);
    const w = 1.0 - E2 * Math.sin(phi) ** 2;
    this.scale = [(A * (1.0 - E2)) / (w * Math.sqrt(w)) + this.alt0, (A / Math.sqrt(w) + this.alt0) * Math.cos(phi)];
  }

  ecef(lat, lon) {
    const phi = lat * RAD;
    const lam = lon * RAD;
    const sp = Math.sin(phi);
    const cp = Math.cos(phi);
    const n = A / Math.sqrt(1.0 - E2 * sp * sp);
    const h = this.alt0;
    return [(n + h) * cp * Math.cos(lam), (n + h) * cp * Math.sin(lam), (n * (1.0 - E2) + h) * sp];
  }

  /** [north, east] of a latitude/longitude (m) */
  toNorthEast(lat, lon) {
    const [x, y, z] = this.ecef(lat, lon);
    const [dx, dy, dz] = [x - this.ecef0[0], y - this.ecef0[1], z - this.ecef0[2]];
    const [sp, cp, sl, cl] = this.trig;
    return [-sp * cl * dx - sp * sl * dy + cp * dz, -sl * dx + cl * dy];
  }

  /** [lat, lon] (deg) of a fleet NED point */
  toLatLon(north, east) {
    const [rn, re] = this.scale;
    let lat = this.lat0 + north / rn / RAD;
    let lon = this.lon0 + east / re / RAD;
    for (let i = 0; i < 4; i++) {
      const [n, e] = this.toNorthEast(lat, lon);
      lat += (north - n) / rn / RAD;
      lon += (east - e) / re / RAD;
    }
    return [lat, ((((lon + 180) % 360) + 360) % 360) - 180];
  }
}

/** "47.397742° N  8.545594° E": 6 decimals = 0.1 m, as QGroundControl shows them */
export function formatLatLon(lat, lon) {
  return `${Math.abs(lat).toFixed(6)}° ${lat < 0 ? "S" : "N"}  ${Math.abs(lon).toFixed(6)}° ${lon < 0 ? "W" : "E"}`;
}

export class CursorReadout {
  /** @param {HTMLElement} el */
  constructor(el) {
    this.el = el;
    this.plane = null;
    this.key = "";
    this.last = null;
  }

  /** @param {number[] | null} origin GET /api/fleet "origin" */
  setOrigin(origin) {
    const valid = Array.isArray(origin) && origin.length === 3 && origin.every(Number.isFinite);
    const key = valid ? origin.join(",") : "";
    if (key === this.key) return;
    this.key = key;
    this.plane = valid ? new LocalTangentPlane(origin) : null;
    if (this.last) this.show(...this.last);
  }

  /** cursor at fleet NED (north x, east y) metres */
  show(x, y) {
    this.last = [x, y];
    const ned = `N ${x.toFixed(1)}  E ${y.toFixed(1)} m`;
    if (!this.plane) {
      this.el.textContent = ned;
      this.el.title = "latitude/longitude appear once the fleet origin is known";
      return;
    }
    this.el.textContent = `${ned}  ·  ${formatLatLon(...this.plane.toLatLon(x, y))}`;
    this.el.title = "cursor position: fleet NED and latitude/longitude (WGS-84)";
  }
}
