// The remote scene drawn from state frames (what the TOP's camera shows), like the virtual
// environment of the paper's Experiment A (Fig. 5): the object's surface with its areas, the
// slave tool as a ball on a rod, the tool's projection on the surface and its shadow as depth
// cues, and the surface darkened where the tool presses. World frame of the stations (z up), SI.
//
// A perspective projection drawn with the browser's 2D canvas, not WebGL: the scene is a box, a
// ball and a few discs, and a WebGL canvas costs the most where the console is weakest. Without a
// GPU (software compositing) the browser reads every WebGL frame back from its GPU process with
// the page's main thread waiting (measured: +26 ms p50 per frame and 36 % of a core on a two-core
// machine beside the 1 kHz loops); a 2D canvas is drawn in the page's own process and handed to
// the compositor as it is. With a GPU the 2D canvas is accelerated as well. Drawn only when a new
// frame (or a resize) needs it.

const TOOL_R = 0.008;      // [m] ball radius (drawing only)
const ROD_R = 0.0025;      // [m] rod radius
const ROD_LEN = 0.3;       // [m]
const DENT_SIGMA = 0.012;  // [m] width of the drawn dent
const FOV_DEG = 34;        // vertical field of view of the camera
const NEAR = 0.01;         // [m] nothing closer to the camera is drawn
const THICK = 0.03;        // [m] drawn thickness of the object
const TABLE_Z = -0.03;     // [m] height of the table grid
const BG = "#0b0d10";

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => { const n = Math.hypot(...a); return n > 0 ? mul(a, 1 / n) : [0, 0, 1]; };

// rotation taking the z axis to the unit vector n (Rodrigues), as columns e1, e2, n
function planeFrame(n) {
  const z = [0, 0, 1], c = dot(z, n);
  if (c < -0.999999) return [[1, 0, 0], [0, -1, 0], n];  // half a turn about x
  const v = cross(z, n), k = 1 / (1 + c);
  const R = [[c + v[0] * v[0] * k, v[0] * v[1] * k - v[2], v[0] * v[2] * k + v[1]],
    [v[1] * v[0] * k + v[2], c + v[1] * v[1] * k, v[1] * v[2] * k - v[0]],
    [v[2] * v[0] * k - v[1], v[2] * v[1] * k + v[0], c + v[2] * v[2] * k]];
  return [[R[0][0], R[1][0], R[2][0]], [R[0][1], R[1][1], R[2][1]], n];
}

export class RemoteScene {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d", { alpha: false });
    if (!this.ctx) throw new Error("no 2D canvas");
    this.ratio = Math.min(window.devicePixelRatio || 1, 2);
    this._w = this._h = -1;
    // the canvas's size is read only after the observer reports a change: reading clientWidth at
    // every frame, right after the force bar's style changed, forced a style and layout pass in
    // the middle of the frame (0.3 ms each, twice per frame, in a Chrome trace)
    this._sizeDirty = true;
    if (window.ResizeObserver) new ResizeObserver(() => { this._sizeDirty = true; }).observe(canvas);
    this.dirty = true;
    this.contact = false;
    this.tool = [0, 0, 0.1];
    this.depth = 0;
    this.setWorld({ normal: [0, 0, 1], offset_m: 0, area_width_m: 0.04, area_depth_m: 0.12, n_areas: 1 }, [0, 0, 0.1]);
  }

  setWorld(world, start) {
    const n = norm(world.normal);
    this.world = world;
    this.normal = n;
    this.frame = planeFrame(n);
    this.origin = mul(n, world.offset_m);
    this.ax = world.area_width_m * world.n_areas;  // the stiffness areas (the plane goes on beyond them)
    this.wx = Math.max(this.ax, 0.12);
    this.wy = Math.max(world.area_depth_m, 0.12);
    // camera: in front of and above the object, looking at the space between surface and start
    const s = start || [0, 0, 0.1];
    const target = add(this.origin, mul(n, Math.max(0.02, 0.45 * dot(sub(s, this.origin), n))));
    this.target = target;
    this.eye = add(target, [0, -0.30, 0.17]);
    const f = norm(sub(target, this.eye)), r = norm(cross(f, [0, 0, 1]));
    this.view = { f, r, u: cross(r, f) };
    this._place(s, 0, false);
  }

  // video: {x: [3], depth, contact} of the displayed frame
  update(video) {
    if (!video || !video.x || video.x[0] === null) return;
    this._place(video.x.slice(), video.contact ? (video.depth || 0) : 0, !!video.contact);
  }

  _place(p, depth, contact) {
    this.tool = p;
    this.depth = depth;
    this.contact = contact;
    this.dirty = true;
  }

  // object-local (x, y, z) -> world
  _local(x, y, z) {
    const [e1, e2, n] = this.frame, o = this.origin;
    return [o[0] + e1[0] * x + e2[0] * y + n[0] * z, o[1] + e1[1] * x + e2[1] * y + n[1] * z,
      o[2] + e1[2] * x + e2[2] * y + n[2] * z];
  }

  _cam(p) {
    const d = sub(p, this.eye), v = this.view;
    return [dot(d, v.r), dot(d, v.u), dot(d, v.f)];
  }

  _screen(c) {  // camera coordinates (depth > 0) -> CSS pixels
    return [this._cw / 2 + (c[0] / c[2]) * this._focal, this._ch / 2 - (c[1] / c[2]) * this._focal];
  }

  _proj(p) {
    const c = this._cam(p);
    return c[2] > NEAR ? this._screen(c) : null;
  }

  // a segment, clipped to the near plane
  _line(a, b) {
    let ca = this._cam(a), cb = this._cam(b);
    if (ca[2] < NEAR && cb[2] < NEAR) return;
    if (ca[2] < NEAR || cb[2] < NEAR) {
      const t = (NEAR - ca[2]) / (cb[2] - ca[2]);
      const m = [ca[0] + t * (cb[0] - ca[0]), ca[1] + t * (cb[1] - ca[1]), NEAR];
      if (ca[2] < NEAR) ca = m; else cb = m;
    }
    const sa = this._screen(ca), sb = this._screen(cb), g = this.ctx;
    g.moveTo(sa[0], sa[1]);
    g.lineTo(sb[0], sb[1]);
  }

  _poly(pts) {  // world points -> a closed path (false when a point is behind the camera)
    const s = pts.map((p) => this._proj(p));
    if (s.some((q) => q === null)) return false;
    const g = this.ctx;
    g.beginPath();
    g.moveTo(s[0][0], s[0][1]);
    for (let i = 1; i < s.length; i++) g.lineTo(s[i][0], s[i][1]);
    g.closePath();
    return true;
  }

  // the disc of radius r [m] at world point c in the object's plane, as an affine map of the unit disc
  _disc(c, r) {
    const [e1, e2] = this.frame;
    const p0 = this._proj(c), p1 = this._proj(add(c, mul(e1, r))), p2 = this._proj(add(c, mul(e2, r)));
    if (!p0 || !p1 || !p2) return false;
    const k = this.ratio;
    this.ctx.setTransform(k * (p1[0] - p0[0]), k * (p1[1] - p0[1]), k * (p2[0] - p0[0]), k * (p2[1] - p0[1]), k * p0[0], k * p0[1]);
    return true;
  }

  resize() {
    if (!this._sizeDirty && window.ResizeObserver) return;
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    if (w === 0 || h === 0) return;  // hidden (image frames shown): read again when it is shown
    this._sizeDirty = false;
    if (this._w !== w || this._h !== h) {
      this._w = w; this._h = h;
      this.canvas.width = Math.round(w * this.ratio);
      this.canvas.height = Math.round(h * this.ratio);
      this.dirty = true;
    }
  }

  setResolution(ratio) {
    this.ratio = ratio;
    this._w = -1;
    this._sizeDirty = true;
    this.dirty = true;
  }

  // draws when something changed; returns the time it took [ms] (0: nothing to draw)
  render() {
    this.resize();
    if (!this.dirty || this._w <= 0) return 0;
    const t0 = performance.now();
    this._draw();
    this.dirty = false;
    return Math.max(performance.now() - t0, 1e-3);
  }

  _draw() {
    const g = this.ctx, k = this.ratio;
    this._cw = this._w; this._ch = this._h;
    this._focal = (this._ch / 2) / Math.tan((FOV_DEG * Math.PI) / 360);
    g.setTransform(k, 0, 0, k, 0, 0);
    g.fillStyle = BG;
    g.fillRect(0, 0, this._cw, this._ch);
    // the table under the object
    g.lineWidth = 1;
    for (let i = -12; i <= 12; i++) {
      const c = i * 0.025;
      g.beginPath();
      this._line([c, -0.3, TABLE_Z], [c, 0.3, TABLE_Z]);
      this._line([-0.3, c, TABLE_Z], [0.3, c, TABLE_Z]);
      g.strokeStyle = i === 0 ? "#2a3038" : "#20252c";
      g.stroke();
    }
    // the object: the box's faces that look at the camera (a convex box: they never overlap)
    const hx = this.wx / 2, hy = this.wy / 2, n = this.normal;
    const faces = [
      [[-hx, -hy, -THICK], [hx, -hy, -THICK], [hx, -hy, 0], [-hx, -hy, 0]],
      [[hx, hy, -THICK], [-hx, hy, -THICK], [-hx, hy, 0], [hx, hy, 0]],
      [[-hx, hy, -THICK], [-hx, -hy, -THICK], [-hx, -hy, 0], [-hx, hy, 0]],
      [[hx, -hy, -THICK], [hx, hy, -THICK], [hx, hy, 0], [hx, -hy, 0]],
    ];
    const centre = this._local(0, 0, -THICK / 2);
    for (const f of faces) {
      const w = f.map((q) => this._local(...q));
      const mid = mul(add(add(w[0], w[1]), add(w[2], w[3])), 0.25);
      if (dot(sub(this.eye, mid), sub(mid, centre)) <= 0) continue;  // faces away from the camera
      if (this._poly(w)) { g.fillStyle = "#74504b"; g.fill(); }
    }
    const top = [this._local(-hx, -hy, 0), this._local(hx, -hy, 0), this._local(hx, hy, 0), this._local(-hx, hy, 0)];
    const topSeen = dot(sub(this.eye, this.origin), n) > 0;
    const front = this._proj(this._local(0, -hy, 0)), back = this._proj(this._local(0, hy, 0));
    if (topSeen && front && back && this._poly(top)) {
      const grad = g.createLinearGradient(front[0], front[1], back[0], back[1]);
      grad.addColorStop(0, "#d2a197");  // lit front, darker back
      grad.addColorStop(1, "#a87d75");
      g.fillStyle = grad;
      g.fill();
      g.save();
      g.clip();  // dent and shadow lie on the surface
      this._onSurface();
      g.restore();
      g.setTransform(k, 0, 0, k, 0, 0);
      g.beginPath();
      for (let i = 1; i < this.world.n_areas; i++) {  // thin borders between the areas (their stiffness is not shown)
        const x = -this.ax / 2 + i * this.world.area_width_m;
        this._line(this._local(x, -hy, 0), this._local(x, hy, 0));
      }
      g.strokeStyle = "#6e4a44";
      g.stroke();
    }
    this._drawTool();
    g.setTransform(1, 0, 0, 1, 0, 0);
  }

  _onSurface() {
    const g = this.ctx, p = this.tool, n = this.normal;
    const h = dot(p, n) - this.world.offset_m;
    const proj = sub(p, mul(n, h));
    const hh = Math.max(0, h);
    if (this.contact && this.depth > 0 && this._disc(proj, 2.5 * DENT_SIGMA)) {  // the dent darkens with its depth
      const shade = Math.min(1, this.depth / 0.006) * 0.5;
      const rg = g.createRadialGradient(0, 0, 0, 0, 0, 1);
      rg.addColorStop(0, `rgba(40,20,18,${shade.toFixed(3)})`);
      rg.addColorStop(1, "rgba(40,20,18,0)");
      g.fillStyle = rg;
      g.beginPath(); g.arc(0, 0, 1, 0, 2 * Math.PI); g.fill();
    }
    // soft shadow straight below the tool: it shrinks and darkens as the tool comes down
    if (this._disc(proj, 0.012 + 0.25 * hh)) {
      const a = Math.max(0.15, 0.75 - 4 * hh);
      const rg = g.createRadialGradient(0, 0, 0, 0, 0, 1);
      rg.addColorStop(0, `rgba(0,0,0,${a.toFixed(3)})`);
      rg.addColorStop(1, "rgba(0,0,0,0)");
      g.fillStyle = rg;
      g.beginPath(); g.arc(0, 0, 1, 0, 2 * Math.PI); g.fill();
    }
    // the tool's projection on the surface (the white point of Fig. 5), a ring while in contact
    if (this._disc(proj, 0.0035)) {
      g.fillStyle = "#ffffff";
      g.beginPath(); g.arc(0, 0, 1, 0, 2 * Math.PI); g.fill();
    }
    if (this.contact && this._disc(proj, 0.0085)) {
      g.fillStyle = "rgba(255,160,40,0.95)";
      g.beginPath(); g.arc(0, 0, 1, 0, 2 * Math.PI); g.arc(0, 0, 0.006 / 0.0085, 0, 2 * Math.PI, true); g.fill();
    }
  }

  _drawTool() {
    const g = this.ctx, k = this.ratio, p = this.tool;
    const c = this._cam(p);
    if (c[2] <= NEAR) return;
    g.setTransform(k, 0, 0, k, 0, 0);
    const s = this._screen(c), rpx = (TOOL_R / c[2]) * this._focal;
    // the rod: a cylinder along world z above the ball
    g.beginPath();
    this._line(add(p, [0, 0, TOOL_R * 0.6]), add(p, [0, 0, ROD_LEN]));
    g.lineWidth = Math.max(1, (2 * ROD_R / c[2]) * this._focal);
    g.lineCap = "butt";
    g.strokeStyle = "#6f7883";
    g.stroke();
    // the ball, lit from the upper left like the scene's light
    const lit = this.contact ? "#fff2e0" : "#ffffff", body = this.contact ? "#ffd9a8" : "#e4e8ee", rim = this.contact ? "#9c7a55" : "#7d8591";
    const rg = g.createRadialGradient(s[0] - 0.35 * rpx, s[1] - 0.4 * rpx, 0.1 * rpx, s[0], s[1], rpx);
    rg.addColorStop(0, lit);
    rg.addColorStop(0.55, body);
    rg.addColorStop(1, rim);
    g.fillStyle = rg;
    g.beginPath(); g.arc(s[0], s[1], Math.max(1, rpx), 0, 2 * Math.PI); g.fill();
  }

  // metres of motion per CSS pixel of drag near the object (the hand moves what the eye sees)
  metresPerPixel() {
    const dist = Math.hypot(...sub(this.eye, this.target));
    const hgt = 2 * dist * Math.tan((FOV_DEG * Math.PI) / 360);
    return hgt / Math.max(1, this.canvas.clientHeight);
  }
}
