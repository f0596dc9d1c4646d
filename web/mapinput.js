// Pointer and wheel input of the top-down map (mapview.js): what is under the pointer (an
// obstacle, a waypoint of the draft, a leg between two) and the gestures - wheel zoom, drag to
// pan, drag an obstacle or a draft waypoint, click to add an obstacle, a prism corner or a
// waypoint, right-click to delete one. Each function takes the MapView; the view's state
// (tool, draft, drag, moving, selection) stays on it, so drawing reads what input changed.
import { obstacleClearance } from "./geometry.js";

const CLICK_SLOP_PX = 4;

export function eventPos(map, ev) {
  const r = map.canvas.getBoundingClientRect();
  return [ev.clientX - r.left, ev.clientY - r.top];
}

/** The obstacle under screen point (sx, sy), with a few pixels of slack for thin ones. */
export function obstacleAt(map, sx, sy) {
  const [x, y] = map.view.toWorld(sx, sy);
  const slack = 6 / map.view.scale;
  let best = null;
  let bestD = Infinity;
  for (const o of map.store.obstacles) {
    const d = obstacleClearance(o, x, y);
    if (d <= slack && d < bestD) {
      best = o;
      bestD = d;
    }
  }
  return best;
}

export function draftPointAt(map, sx, sy) {
  if (!map.draft) return -1;
  const pts = map.draft.points;
  for (let i = pts.length - 1; i >= 0; i--) {
    const [px, py] = map.view.toScreen(pts[i][0], pts[i][1]);
    if (Math.hypot(px - sx, py - sy) <= 8) return i;
  }
  return -1;
}

/** Index i of the draft leg (point i -> i + 1) within a few pixels of (sx, sy), else -1. */
export function draftLegAt(map, sx, sy) {
  if (!map.draft) return -1;
  const pts = map.draft.points;
  let best = -1;
  let bestD = 6;
  for (let i = 0; i + 1 < pts.length; i++) {
    const [ax, ay] = map.view.toScreen(pts[i][0], pts[i][1]);
    const [bx, by] = map.view.toScreen(pts[i + 1][0], pts[i + 1][1]);
    const len2 = (bx - ax) ** 2 + (by - ay) ** 2;
    const u = len2 > 0 ? Math.max(0, Math.min(1, ((sx - ax) * (bx - ax) + (sy - ay) * (by - ay)) / len2)) : 0;
    const d = Math.hypot(sx - (ax + u * (bx - ax)), sy - (ay + u * (by - ay)));
    if (d < bestD && u > 0 && u < 1) {
      best = i;
      bestD = d;
    }
  }
  return best;
}

export function bindMapInput(map) {
  const c = map.canvas;
  c.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const [sx, sy] = eventPos(map, ev);
    map.view.zoomAt(sx, sy, Math.exp(-ev.deltaY * 0.0015));
    map.takeView();
    map.dirty = true;
  }, { passive: false });

  // The view never re-fits itself under the operator's pointer (a click would land elsewhere).
  c.addEventListener("pointerenter", () => (map.hover = true));
  c.addEventListener("pointerleave", () => {
    map.hover = false;
    map.pointer = null;
  });
  c.addEventListener("dblclick", () => {
    if (map.tool === "prism") map.finishPrism();
    else map.fit();
  });

  c.addEventListener("contextmenu", (ev) => {
    if (map.tool !== "waypoints" || !map.draft) return;
    ev.preventDefault();
    const i = draftPointAt(map, ...eventPos(map, ev));
    if (i >= 0) {
      map.draft.points.splice(i, 1);
      map.draft.selected = -1;
      map.hooks.onDraftChange();
      map.dirty = true;
    }
  });

  c.addEventListener("pointerdown", (ev) => {
    if (ev.button !== 0) return;
    const [sx, sy] = eventPos(map, ev);
    c.setPointerCapture(ev.pointerId);
    const d = { sx, sy, lastX: sx, lastY: sy, moved: false, kind: "pan", target: null };
    if (map.tool === "select") {
      const o = obstacleAt(map, sx, sy);
      if (o) {
        d.kind = "obstacle";
        d.target = o;
        map.moving = { id: o.id, dx: 0, dy: 0 };
      }
    } else if (map.tool === "waypoints" && map.draft) {
      const i = draftPointAt(map, sx, sy);
      if (i >= 0) {
        d.kind = "waypoint";
        d.target = i;
        map.draft.selected = i;
        map.hooks.onDraftChange();
      } else {
        d.kind = "click";
      }
    } else if (map.tool === "obstacle" || map.tool === "prism") {
      d.kind = "click";
    }
    map.drag = d;
  });

  c.addEventListener("pointermove", (ev) => {
    const [sx, sy] = eventPos(map, ev);
    map.pointer = [sx, sy];
    const [wx, wy] = map.view.toWorld(sx, sy);
    map.hooks.onCursor(wx, wy);
    const d = map.drag;
    if (!d) return;
    if (!d.moved && Math.hypot(sx - d.sx, sy - d.sy) > CLICK_SLOP_PX) {
      d.moved = true;
      if (d.kind === "click") d.kind = "pan";
      c.classList.add("dragging");
    }
    if (!d.moved) return;
    if (d.kind === "pan") {
      map.view.panBy(sx - d.lastX, sy - d.lastY);
      map.takeView();
      if (map.show.follow) {
        map.show.follow = false;
        map.hooks.onFollowOff?.();
      }
    } else if (d.kind === "obstacle") {
      const [x0, y0] = map.view.toWorld(d.sx, d.sy);
      map.moving = { id: d.target.id, dx: wx - x0, dy: wy - y0 };
    } else if (d.kind === "waypoint") {
      const p = map.draft.points[d.target];
      p[0] = wx;
      p[1] = wy;
      map.hooks.onDraftChange();
    }
    d.lastX = sx;
    d.lastY = sy;
    map.dirty = true;
  });

  const finish = (ev) => {
    const d = map.drag;
    map.drag = null;
    c.classList.remove("dragging");
    if (!d) return;
    const [sx, sy] = eventPos(map, ev);
    const [wx, wy] = map.view.toWorld(sx, sy);
    if (d.kind === "obstacle") {
      if (d.moved && map.moving) {
        map.hooks.onMoveObstacle(d.target, map.moving.dx, map.moving.dy);
      } else {
        map.moving = null;
        map.selectedObstacle = d.target.id;
        map.hooks.onSelectObstacle(d.target);
      }
    } else if (d.kind === "click" && !d.moved && ev.type === "pointerup") {
      if (map.tool === "obstacle") map.hooks.onAddObstacle(wx, wy);
      else if (map.tool === "prism" && map.prism) {
        // a double-click's second click lands on the last corner: not a new one
        const last = map.prism[map.prism.length - 1];
        if (!last || Math.hypot(...map.view.toScreen(last[0], last[1]).map((v, k) => v - [sx, sy][k])) > 4) {
          map.prism.push([wx, wy]);
          map.hooks.onPrismChange?.(map.prism.length);
        }
      }
      else if (map.tool === "waypoints" && map.draft) {
        const alt = map.hooks.draftAltitude ? map.hooks.draftAltitude() : 5;
        // on a leg: insert between its ends (at their altitude); elsewhere: append
        const leg = draftLegAt(map, sx, sy);
        const at = leg >= 0 ? leg + 1 : map.draft.points.length;
        const z = leg >= 0 ? (map.draft.points[leg][2] + map.draft.points[leg + 1][2]) / 2 : -alt;
        map.draft.points.splice(at, 0, [wx, wy, Number.isFinite(z) ? z : -alt]);
        map.draft.selected = at;
        map.hooks.onDraftChange();
      }
    } else if (d.kind === "pan" && !d.moved && map.tool === "select") {
      map.selectedObstacle = null;
      map.hooks.onSelectObstacle(null);
    }
    map.dirty = true;
  };
  c.addEventListener("pointerup", finish);
  c.addEventListener("pointercancel", finish);
}
