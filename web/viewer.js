// 3D views of a job: scans, volumes, the damage heat map and toolpaths, from
// the daemon's binary display buffers (server/src/http/display.rs: "MCD1",
// u32 header length, JSON header, little-endian buffers). Renders on demand,
// not in a loop, so a tablet's GPU idles while nobody touches the view.
import * as THREE from 'three';
import { OrbitControls } from '/assets/vendor/three/OrbitControls.js';

/** Parses a display answer into its header and typed views of its buffers. */
export function decodeDisplay(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 4));
  if (magic !== 'MCD1') throw new Error('the display answer does not start with MCD1');
  const len = new DataView(buf).getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, len)));
  const base = 8 + len;
  const buffers = {};
  for (const b of header.buffers) {
    const n = b.count * b.components;
    buffers[b.name] = b.type === 'u32'
      ? new Uint32Array(buf, base + b.offset, n)
      : new Float32Array(buf, base + b.offset, n);
  }
  return { header, buffers };
}

/** Colour of a deviation t in [0, 1]: blue (below nominal) → green → red (above). */
export function heat(t) {
  const c = new THREE.Color();
  c.setHSL((1 - Math.min(1, Math.max(0, t))) * 0.66, 0.9, 0.5);
  return c;
}

export function heatGradientCss() {
  const stops = [];
  for (let i = 0; i <= 10; i++) stops.push(`#${heat(1 - i / 10).getHexString()} ${i * 10}%`);
  return `linear-gradient(180deg, ${stops.join(', ')})`;
}

export class JobViewer {
  constructor(canvas) {
    this.canvas = canvas;
    // preserveDrawingBuffer: the browser test reads the pixels back.
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x0d1318);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.1, 100000);
    this.camera.up.set(0, 0, 1); // machine Z up
    this.controls = new OrbitControls(this.camera, canvas);
    this.drawn = [];
    this.controls.addEventListener('change', () => this.render());
    // Once someone turns the view, new layers no longer move the camera.
    this.controls.addEventListener('start', () => { this.userMoved = true; });
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x334455, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.set(1, -1, 2);
    this.scene.add(sun);
    this.layers = new Map();
    this.box = new THREE.Box3();
    this.marker = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 12),
      new THREE.MeshBasicMaterial({ color: 0xffdd00, depthTest: false }));
    // Drawn last and through the volumes: the tool is inside the part.
    this.marker.renderOrder = 999;
    this.marker.visible = false;
    this.scene.add(this.marker);
    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(canvas);
    this.resize();
  }

  resize() {
    const w = this.canvas.clientWidth || 640, h = this.canvas.clientHeight || 460;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  /** Draws on the next animation frame: many changes, one frame (a
   *  software-rendered 150k-point frame costs tens of ms). */
  render() {
    if (this.disposed || this.frame) return;
    this.frame = requestAnimationFrame(() => {
      this.frame = null;
      if (this.disposed) return;
      this.renderer.render(this.scene, this.camera);
      for (const f of this.drawn.splice(0)) f();
    });
  }

  /** Resolves once the scene as it is now has been drawn. */
  flush() {
    return new Promise((ok) => { this.drawn.push(ok); this.render(); });
  }

  /** Adds a layer from a decoded display answer. */
  add(key, decoded, opts = {}) {
    const { header, buffers } = decoded;
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(buffers.position, 3));
    let obj;
    if (header.kind === 'mesh') {
      geom.setIndex(new THREE.BufferAttribute(buffers.index, 1));
      geom.computeVertexNormals();
      obj = new THREE.Mesh(geom, new THREE.MeshStandardMaterial({
        color: opts.color ?? 0x9aa7b4, metalness: 0.2, roughness: 0.6, side: THREE.DoubleSide,
        transparent: opts.opacity !== undefined, opacity: opts.opacity ?? 1, depthWrite: opts.opacity === undefined,
      }));
    } else if (header.kind === 'points') {
      const mat = new THREE.PointsMaterial({ size: opts.size ?? 1.5, sizeAttenuation: false, color: opts.color ?? 0xc9d1d9 });
      if (buffers.scalar && header.scalar) {
        const { min, max } = opts.range ?? header.scalar;
        const span = max - min || 1;
        const colors = new Float32Array(buffers.scalar.length * 3);
        buffers.scalar.forEach((v, i) => {
          const c = heat((v - min) / span);
          colors[3 * i] = c.r; colors[3 * i + 1] = c.g; colors[3 * i + 2] = c.b;
        });
        geom.setAttribute('color', new THREE.BufferAttribute(colors, 3));
        mat.vertexColors = true;
        mat.color = new THREE.Color(0xffffff);
      }
      obj = new THREE.Points(geom, mat);
    } else {
      // Toolpath: feeds in colour, rapids dim.
      const colors = new Float32Array(buffers.rapid.length * 3);
      const feed = new THREE.Color(opts.color ?? 0x58a6ff), rapid = new THREE.Color(0x55606b);
      buffers.rapid.forEach((r, i) => {
        const c = r > 0.5 ? rapid : feed;
        colors[3 * i] = c.r; colors[3 * i + 1] = c.g; colors[3 * i + 2] = c.b;
      });
      geom.setAttribute('color', new THREE.BufferAttribute(colors, 3));
      obj = new THREE.Line(geom, new THREE.LineBasicMaterial({ vertexColors: true }));
    }
    if (opts.matrix) {
      obj.matrixAutoUpdate = false;
      obj.matrix.fromArray(opts.matrix).transpose(); // row-major → three's column-major
    }
    this.remove(key);
    this.scene.add(obj);
    this.layers.set(key, { obj, decoded });
    obj.updateMatrixWorld(true);
    this.fit();
    return obj;
  }

  remove(key) {
    const l = this.layers.get(key);
    if (l) {
      this.scene.remove(l.obj);
      l.obj.geometry.dispose();
      l.obj.material.dispose();
      this.layers.delete(key);
    }
  }

  setVisible(key, visible) {
    const l = this.layers.get(key);
    if (l) { l.obj.visible = visible; this.render(); }
  }

  isVisible(key) { return this.layers.get(key)?.obj.visible ?? false; }

  fit() {
    // Frame the part: scans and volumes. A toolpath's first rapid comes from
    // the machine's home and would shrink the part to a dot.
    const box = new THREE.Box3();
    for (const { obj } of this.layers.values()) if (!obj.isLine) box.expandByObject(obj);
    if (box.isEmpty()) for (const { obj } of this.layers.values()) box.expandByObject(obj);
    if (box.isEmpty()) { this.render(); return; }
    const first = !this.userMoved;
    this.box = box;
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const center = box.getCenter(new THREE.Vector3());
    this.marker.scale.setScalar(size / 50);
    if (first) {
      this.controls.target.copy(center);
      this.camera.position.copy(center).add(new THREE.Vector3(0.55, -0.8, 0.6).multiplyScalar(size));
      this.camera.near = size / 1000; this.camera.far = size * 100;
      this.camera.updateProjectionMatrix();
      this.controls.update();
    }
    this.render();
  }

  /** Puts the live-position marker on the toolpath `key` at `programLine`. */
  showProgramLine(key, programLine) {
    const l = this.layers.get(key);
    if (!l || !programLine) { this.marker.visible = false; this.render(); return null; }
    const { line, position } = l.decoded.buffers;
    let idx = 0;
    for (let i = 0; i < line.length; i++) { if (line[i] <= programLine) idx = i; else break; }
    this.marker.position.set(position[3 * idx], position[3 * idx + 1], position[3 * idx + 2]);
    this.marker.visible = true;
    this.render();
    return idx;
  }

  dispose() {
    this.disposed = true;
    if (this.frame) cancelAnimationFrame(this.frame);
    this.resizeObserver.disconnect();
    this.controls.dispose();
    for (const k of [...this.layers.keys()]) this.remove(k);
    this.renderer.dispose();
  }
}
