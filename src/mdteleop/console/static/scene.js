// The remote scene drawn from state frames (what the TOP's camera shows), like the virtual
// environment of the paper's Experiment A (Fig. 5): the object's surface with its areas, the
// slave tool as a ball on a rod, the tool's projection on the surface and its shadow as depth
// cues, and the surface dented where the tool presses. World frame of the stations (z up), SI.
// Drawn only when a new frame (or a resize) needs it, with unlit materials (shading baked into
// vertex colours) except for the small ball: software WebGL and weak GPUs pay per pixel.
import * as THREE from "./vendor/three/three.module.min.js";

const TOOL_R = 0.008;      // [m] ball radius (drawing only)
const DENT_SIGMA = 0.012;  // [m] width of the drawn dent

export class RemoteScene {
  constructor(canvas) {
    this.canvas = canvas;
    const r = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: false });
    r.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer = r;
    const scene = new THREE.Scene();
    scene.background = new THREE.Color(0x0b0d10);
    this.scene = scene;
    const cam = new THREE.PerspectiveCamera(34, 1, 0.01, 5);
    cam.up.set(0, 0, 1);
    this.camera = cam;
    scene.add(new THREE.HemisphereLight(0xdfe8f5, 0x202428, 1.1));
    const sun = new THREE.DirectionalLight(0xffffff, 2.2);
    sun.position.set(-0.15, -0.25, 0.6);
    scene.add(sun);
    const grid = new THREE.GridHelper(0.6, 24, 0x2a3038, 0x20252c);  // the table under the object
    grid.rotation.x = Math.PI / 2;
    grid.position.z = -0.03;
    scene.add(grid);
    // slave tool: ball + rod
    const tool = new THREE.Group();
    const ball = new THREE.Mesh(new THREE.SphereGeometry(TOOL_R, 32, 16),
      new THREE.MeshLambertMaterial({ color: 0xf2f4f7 }));
    const rod = new THREE.Mesh(new THREE.CylinderGeometry(0.0025, 0.0025, 0.3, 12),
      new THREE.MeshBasicMaterial({ color: 0x6f7883 }));
    rod.rotation.x = Math.PI / 2;
    rod.position.z = 0.15 + TOOL_R * 0.6;
    tool.add(ball, rod);
    scene.add(tool);
    this.tool = tool;
    this.ballMat = ball.material;
    // projection of the tool on the surface (the white point of Fig. 5)
    this.mark = new THREE.Mesh(new THREE.CircleGeometry(0.0035, 24), new THREE.MeshBasicMaterial({ color: 0xffffff }));
    this.ring = new THREE.Mesh(new THREE.RingGeometry(0.006, 0.0085, 32),
      new THREE.MeshBasicMaterial({ color: 0xffa028, transparent: true, opacity: 0.0 }));
    // soft shadow straight below the tool: it shrinks and darkens as the tool comes down
    this.shadow = new THREE.Mesh(new THREE.CircleGeometry(1, 32),
      new THREE.MeshBasicMaterial({ map: blobTexture(), transparent: true, depthWrite: false, color: 0x000000 }));
    scene.add(this.shadow, this.mark, this.ring);
    this.dirty = true;
    this.object = null;
    this.world = null;
    this.contact = false;
    this.setWorld({ normal: [0, 0, 1], offset_m: 0, area_width_m: 0.04, area_depth_m: 0.12, n_areas: 1 }, [0, 0, 0.1]);
  }

  setWorld(world, start) {
    if (this.object) this.scene.remove(this.object);
    const n = new THREE.Vector3(...world.normal).normalize();
    const ax = world.area_width_m * world.n_areas;  // the stiffness areas (the plane goes on beyond them)
    const wx = Math.max(ax, 0.12), wy = Math.max(world.area_depth_m, 0.12);
    const g = new THREE.Group();
    g.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), n);
    g.position.copy(n.clone().multiplyScalar(world.offset_m));
    const thick = 0.03;
    const side = new THREE.Mesh(new THREE.BoxGeometry(wx, wy, thick), new THREE.MeshBasicMaterial({ color: 0x74504b }));
    side.position.z = -thick / 2 - 0.0004;
    const top = new THREE.PlaneGeometry(wx, wy, 96, 36);
    this.topBase = Float32Array.from(top.attributes.position.array);
    const nv = top.attributes.position.count;
    this.topColor = new Float32Array(3 * nv);
    this.baseColor = new Float32Array(3 * nv);
    const c0 = new THREE.Color(0xd2a197), c1 = new THREE.Color(0xa87d75);  // lit front, darker back
    for (let i = 0; i < nv; i++) {
      const f = (this.topBase[3 * i + 1] / wy) + 0.5;
      const c = c0.clone().lerp(c1, f);
      this.baseColor.set([c.r, c.g, c.b], 3 * i);
    }
    this.topColor.set(this.baseColor);
    top.setAttribute("color", new THREE.BufferAttribute(this.topColor, 3));
    const topMesh = new THREE.Mesh(top, new THREE.MeshBasicMaterial({ vertexColors: true, side: THREE.DoubleSide }));
    g.add(side, topMesh);
    const lineMat = new THREE.LineBasicMaterial({ color: 0x6e4a44 });
    for (let i = 1; i < world.n_areas; i++) {  // thin borders between the areas (their stiffness is not shown)
      const x = -ax / 2 + i * world.area_width_m;
      g.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(x, -wy / 2, 0.0003),
        new THREE.Vector3(x, wy / 2, 0.0003)]), lineMat));
    }
    this.scene.add(g);
    this.object = g;
    this.top = top;
    this.world = world;
    this.normal = n;
    this.dentAt = null;
    // camera: in front of and above the object, looking at the space between surface and start
    const c = g.position.clone();
    const s = new THREE.Vector3(...(start || [0, 0, 0.1]));
    const target = c.clone().add(n.clone().multiplyScalar(Math.max(0.02, 0.45 * s.clone().sub(c).dot(n))));
    this.camera.position.copy(target).add(new THREE.Vector3(0, -0.30, 0.17));
    this.camera.lookAt(target);
    this.target = target;
    this.tool.position.copy(s);
    this._place(s, 0, false);
  }

  // video: {x: [3], depth, contact} of the displayed frame
  update(video) {
    if (!video || !video.x || video.x[0] === null) return;
    const p = new THREE.Vector3(...video.x);
    this._place(p, video.contact ? (video.depth || 0) : 0, !!video.contact);
  }

  _place(p, depth, contact) {
    this.tool.position.copy(p);
    const n = this.normal, d = this.world.offset_m;
    const h = p.dot(n) - d;
    const proj = p.clone().sub(n.clone().multiplyScalar(h));
    const lift = n.clone().multiplyScalar(0.0006);
    const q = this.object.quaternion;
    for (const m of [this.shadow, this.mark, this.ring]) {
      m.position.copy(proj).add(lift);
      m.quaternion.copy(q);
    }
    const hh = Math.max(0, h);
    this.shadow.scale.setScalar(0.012 + 0.25 * hh);
    this.shadow.material.opacity = Math.max(0.15, 0.75 - 4 * hh);
    this.dirty = true;
    this.ring.material.opacity = contact ? 0.95 : 0.0;
    this.ballMat.color.setHex(contact ? 0xffd9a8 : 0xf2f4f7);
    this._dent(proj, contact ? depth : 0);
    this.contact = contact;
  }

  _dent(proj, depth) {
    const pos = this.top.attributes.position, col = this.top.attributes.color;
    const a = pos.array, b = this.topBase, cc = this.topColor, cb = this.baseColor;
    const local = this.object.worldToLocal(proj.clone());
    if (depth <= 0 && !this.dentAt) return;
    const s2 = 2 * DENT_SIGMA * DENT_SIGMA;
    const shade = Math.min(1, depth / 0.006) * 0.5;  // the dent darkens with its depth
    for (let i = 0; i < a.length; i += 3) {
      const dx = b[i] - local.x, dy = b[i + 1] - local.y;
      const gk = depth > 0 ? Math.exp(-(dx * dx + dy * dy) / s2) : 0;
      a[i + 2] = -depth * gk;
      const k = 1 - shade * gk;
      cc[i] = cb[i] * k; cc[i + 1] = cb[i + 1] * k; cc[i + 2] = cb[i + 2] * k;
    }
    pos.needsUpdate = true;
    col.needsUpdate = true;
    this.dentAt = depth > 0 ? local : null;
  }

  resize() {
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    if (w === 0 || h === 0) return;
    if (this._w !== w || this._h !== h) {
      this._w = w; this._h = h;
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
      this.dirty = true;
    }
  }

  setResolution(ratio) {
    this.renderer.setPixelRatio(ratio);
    this._w = -1;
    this.dirty = true;
  }

  // draws when something changed; returns the time it took [ms] (0: nothing to draw)
  render() {
    this.resize();
    if (!this.dirty) return 0;
    const t0 = performance.now();
    this.renderer.render(this.scene, this.camera);
    this.dirty = false;
    return performance.now() - t0;
  }

  // metres of motion per CSS pixel of drag near the object (the hand moves what the eye sees)
  metresPerPixel() {
    const dist = this.camera.position.distanceTo(this.target);
    const hgt = 2 * dist * Math.tan((this.camera.fov * Math.PI / 180) / 2);
    return hgt / Math.max(1, this.canvas.clientHeight);
  }
}

function blobTexture() {
  const c = document.createElement("canvas");
  c.width = c.height = 64;
  const g = c.getContext("2d");
  const grad = g.createRadialGradient(32, 32, 0, 32, 32, 32);
  grad.addColorStop(0, "rgba(255,255,255,1)");
  grad.addColorStop(1, "rgba(255,255,255,0)");
  g.fillStyle = grad;
  g.fillRect(0, 0, 64, 64);
  const t = new THREE.CanvasTexture(c);
  t.colorSpace = THREE.SRGBColorSpace;
  return t;
}
