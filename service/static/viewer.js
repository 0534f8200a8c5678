// The 3D view: the uploaded glTF (GLTFLoader), lit by the bake's probes through three.js's own
// LightProbeGrid (fed by the threejs export, renderer/exports/threejs.py), probes as spheres
// coloured by state or irradiance, volumes as boxes edited with TransformControls. Orbit and fly
// cameras. Renders on demand (a frame when something changed), continuously only while flying.
import * as THREE from 'three';
import { FlyControls } from 'three/addons/controls/FlyControls.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { TransformControls } from 'three/addons/controls/TransformControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { makeProbeGrid } from '/static/vendor/probebake/LightProbeGridLoader.js';

export const STATE_COLORS = [0x2e9e5b, 0xe0b020, 0x9aa0a6, 0xd0342c]; // valid relocated inactive invalid
const VOLUME_COLOR = 0x3a7bd5;
const SELECTED_COLOR = 0xff8c1a;

export class Viewer extends EventTarget {
  constructor(container) {
    super();
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.toneMapping = THREE.ACESFilmicToneMapping;
    this.renderer.toneMappingExposure = 1;
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x15171a);
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
    this.camera.position.set(3, 2, 4);
    this.hemisphere = new THREE.HemisphereLight(0xffffff, 0x40444a, 1.5); // until probes arrive
    this.scene.add(this.hemisphere);
    this.model = null;
    this.grids = [];
    this.probeMeshes = [];
    this.probeData = null;
    this.probeMode = 'state';
    this.volumes = [];       // {object: Object3D (unit box scaled), spec fields}
    this.volumeGroup = new THREE.Group();
    this.scene.add(this.volumeGroup);
    this.selected = null;
    this.bounds = new THREE.Box3(new THREE.Vector3(-1, -1, -1), new THREE.Vector3(1, 1, 1));
    this.firstRenderAt = null;

    this.orbit = new OrbitControls(this.camera, this.renderer.domElement);
    this.orbit.addEventListener('change', () => this.requestRender());
    this.fly = null;
    this.clock = new THREE.Clock();

    this.gizmo = new TransformControls(this.camera, this.renderer.domElement);
    this.gizmo.addEventListener('dragging-changed', (e) => { this.orbit.enabled = !e.value && this.cameraMode === 'orbit'; });
    this.gizmo.addEventListener('change', () => this.requestRender());
    this.gizmo.addEventListener('objectChange', () => {
      if (this.selected) this.dispatchEvent(new CustomEvent('volumechange', { detail: this.selected }));
    });
    this.scene.add(this.gizmo.getHelper());
    this.cameraMode = 'orbit';

    // a click (no drag) on a volume selects it
    this.renderer.domElement.addEventListener('pointerdown', (e) => { this._down = [e.clientX, e.clientY]; });
    this.renderer.domElement.addEventListener('pointerup', (e) => this._pick(e));
    this._resize = () => this.resize();
    window.addEventListener('resize', this._resize);
    this.resize();
    this._pending = false;
    this.requestRender();
  }

  resize() {
    const w = Math.max(this.container.clientWidth, 1);
    const h = Math.max(Math.round(w * (window.innerWidth < 700 ? 0.8 : 0.62)), 1);
    this.renderer.setSize(w, h, false); // the canvas's CSS size is the container's (style.css)
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this._pending) return;
    this._pending = true;
    requestAnimationFrame(() => {
      this._pending = false;
      const delta = this.clock.getDelta();
      if (this.fly) {
        this.fly.update(delta);
        this.requestRender(); // flying: keep the loop running
      }
      this.renderer.render(this.scene, this.camera);
      if (this.model && this.firstRenderAt === null) {
        this.firstRenderAt = performance.now();
        this.dispatchEvent(new CustomEvent('firstrender', { detail: this.firstRenderAt }));
      }
    });
  }

  setExposure(stops) {
    this.renderer.toneMappingExposure = Math.pow(2, stops);
    this.requestRender();
  }

  setCameraMode(mode) {
    this.cameraMode = mode;
    if (mode === 'fly') {
      this.orbit.enabled = false;
      this.fly = new FlyControls(this.camera, this.renderer.domElement);
      this.fly.dragToLook = true;
      this.fly.rollSpeed = 0.6;
      this.fly.movementSpeed = Math.max(this.bounds.getSize(new THREE.Vector3()).length() * 0.25, 0.1);
      this.clock.getDelta();
    } else {
      if (this.fly) { this.fly.dispose(); this.fly = null; }
      const dir = new THREE.Vector3();
      this.camera.getWorldDirection(dir);
      const dist = Math.max(this.camera.position.distanceTo(this.orbit.target), 0.1);
      this.orbit.target.copy(this.camera.position).addScaledVector(dir, dist);
      this.orbit.enabled = true;
      this.orbit.update();
    }
    this.requestRender();
  }

  // ---- the scene --------------------------------------------------------------------------------

  async loadModel(url, headers = {}) {
    const loader = new GLTFLoader();
    loader.setRequestHeader(headers);
    const gltf = await loader.loadAsync(url);
    if (this.model) this._disposeTree(this.model);
    this.model = gltf.scene;
    this.scene.add(this.model);
    this.bounds = new THREE.Box3().setFromObject(this.model);
    if (this.bounds.isEmpty()) this.bounds.set(new THREE.Vector3(-1, -1, -1), new THREE.Vector3(1, 1, 1));
    this.firstRenderAt = null;
    this.frame();
    return this.model;
  }

  frame() {
    const center = this.bounds.getCenter(new THREE.Vector3());
    const radius = Math.max(this.bounds.getSize(new THREE.Vector3()).length() / 2, 1e-3);
    const dist = radius / Math.sin((this.camera.fov * Math.PI) / 360) * 1.02;
    const dir = new THREE.Vector3(0.55, 0.45, 1.0).normalize();
    this.camera.position.copy(center).addScaledVector(dir, dist);
    this.camera.near = Math.max(radius / 1000, 1e-4);
    this.camera.far = radius * 20 + dist;
    this.camera.updateProjectionMatrix();
    this.orbit.target.copy(center);
    this.camera.lookAt(center);
    this.orbit.update();
    this.requestRender();
  }

  // ---- probes -------------------------------------------------------------------------------------

  // grids: the threejs export (lightprobegrid.json + its .bin); null removes them (hemisphere light back)
  setProbeGrids(doc, buffer) {
    for (const g of this.grids) { this.scene.remove(g); if (g.texture) g.texture.dispose(); }
    this.grids = doc ? doc.volumes.map((v) => makeProbeGrid(v, buffer)) : [];
    for (const g of this.grids) this.scene.add(g);
    this.hemisphere.visible = this.grids.length === 0;
    this.requestRender();
  }

  // probes: {volumes: [{positions: Float32Array (N*3), state: Uint8Array (N), sh: Float32Array (N*27)}], spacing}
  setProbes(data) {
    this.probeData = data;
    this._buildProbes();
  }

  setProbeMode(mode) {
    this.probeMode = mode;
    this._buildProbes();
  }

  _buildProbes() {
    for (const m of this.probeMeshes) { this.scene.remove(m); m.geometry.dispose(); m.material.dispose(); }
    this.probeMeshes = [];
    if (!this.probeData || this.probeMode === 'off') { this.requestRender(); return; }
    const color = new THREE.Color();
    const matrix = new THREE.Matrix4();
    for (const vol of this.probeData.volumes) {
      const n = vol.state.length;
      const geometry = new THREE.SphereGeometry(vol.radius, 24, 16);
      let material;
      if (this.probeMode === 'irradiance') {
        // each sphere shaded by its own SH: E(n) / pi on the sphere's normal (what an albedo-1
        // surface facing n sends back), the 9 RGB coefficients packed like three.js's atlas
        for (let t = 0; t < 7; t++) {
          const packed = new Float32Array(4 * n);
          for (let i = 0; i < n; i++) {
            for (let k = 0; k < 4; k++) {
              const f = 4 * t + k;
              packed[4 * i + k] = f < 27 ? vol.sh[27 * i + f] * (vol.window ? vol.window(i, Math.floor(f / 3)) : 1) : 0;
            }
          }
          geometry.setAttribute(`sh${t}`, new THREE.InstancedBufferAttribute(packed, 4));
        }
        material = new THREE.ShaderMaterial({
          vertexShader: `
            attribute vec4 sh0; attribute vec4 sh1; attribute vec4 sh2; attribute vec4 sh3;
            attribute vec4 sh4; attribute vec4 sh5; attribute vec4 sh6;
            varying vec3 vColor;
            void main() {
              vec3 n = normalize(normal);
              vec3 c1 = vec3(sh0.w, sh1.xy), c2 = vec3(sh1.zw, sh2.x), c5 = vec3(sh3.w, sh4.xy), c6 = vec3(sh4.zw, sh5.x);
              vec3 e = sh0.xyz * 0.886227 + 1.023328 * (c1 * n.y + c2 * n.z + sh2.yzw * n.x)
                + 0.858086 * (sh3.xyz * n.x * n.y + c5 * n.y * n.z + sh5.yzw * n.x * n.z)
                + c6 * (0.743125 * n.z * n.z - 0.247708) + sh6.xyz * 0.429043 * (n.x * n.x - n.y * n.y);
              vColor = max(e, vec3(0.0)) / 3.14159265;
              gl_Position = projectionMatrix * modelViewMatrix * instanceMatrix * vec4(position, 1.0);
            }`,
          fragmentShader: `
            varying vec3 vColor;
            void main() {
              gl_FragColor = vec4(vColor, 1.0);
              #include <tonemapping_fragment>
              #include <colorspace_fragment>
            }`,
        });
      } else {
        material = new THREE.MeshBasicMaterial({ toneMapped: false });
      }
      const mesh = new THREE.InstancedMesh(geometry, material, n);
      for (let i = 0; i < n; i++) {
        matrix.makeTranslation(vol.positions[3 * i], vol.positions[3 * i + 1], vol.positions[3 * i + 2]);
        mesh.setMatrixAt(i, matrix);
        if (this.probeMode === 'state') mesh.setColorAt(i, color.setHex(STATE_COLORS[vol.state[i]] ?? 0xffffff));
      }
      mesh.instanceMatrix.needsUpdate = true;
      if (mesh.instanceColor) mesh.instanceColor.needsUpdate = true;
      mesh.name = 'probes';
      this.scene.add(mesh);
      this.probeMeshes.push(mesh);
    }
    this.requestRender();
  }

  // ---- volumes ------------------------------------------------------------------------------------

  addVolume(spec) {
    const box = new THREE.LineSegments(
      new THREE.EdgesGeometry(new THREE.BoxGeometry(1, 1, 1)),
      new THREE.LineBasicMaterial({ color: VOLUME_COLOR, depthTest: false, transparent: true }),
    );
    const pick = new THREE.Mesh(new THREE.BoxGeometry(1, 1, 1),
      new THREE.MeshBasicMaterial({ color: VOLUME_COLOR, transparent: true, opacity: 0.06, depthWrite: false }));
    box.add(pick);
    box.renderOrder = 10;
    box.position.fromArray(spec.center);
    box.scale.set(2 * spec.half_extents[0], 2 * spec.half_extents[1], 2 * spec.half_extents[2]);
    box.quaternion.fromArray(spec.rotation || [0, 0, 0, 1]);
    const entry = { object: box, pick, spec: { ...spec } };
    pick.userData.volume = entry;
    this.volumeGroup.add(box);
    this.volumes.push(entry);
    this.requestRender();
    return entry;
  }

  removeVolume(entry) {
    if (this.selected === entry) this.select(null);
    this.volumeGroup.remove(entry.object);
    entry.object.geometry.dispose();
    this.volumes = this.volumes.filter((v) => v !== entry);
    this.requestRender();
  }

  clearVolumes() {
    for (const v of [...this.volumes]) this.removeVolume(v);
  }

  select(entry) {
    this.selected = entry;
    for (const v of this.volumes) v.object.material.color.setHex(v === entry ? SELECTED_COLOR : VOLUME_COLOR);
    if (entry && this.volumeGroup.visible) this.gizmo.attach(entry.object);
    else this.gizmo.detach();
    this.dispatchEvent(new CustomEvent('select', { detail: entry }));
    this.requestRender();
  }

  setGizmoMode(mode) {
    this.gizmo.setMode(mode);
    this.gizmo.setSpace(mode === 'translate' ? 'world' : 'local');
    this.requestRender();
  }

  showVolumes(on) {
    this.volumeGroup.visible = on;
    if (!on) this.gizmo.detach();
    else if (this.selected) this.gizmo.attach(this.selected.object);
    this.requestRender();
  }

  // the oriented box of a volume entry, from its object (what TransformControls edited)
  boxOf(entry) {
    const o = entry.object;
    return {
      center: o.position.toArray(),
      half_extents: [Math.abs(o.scale.x) / 2, Math.abs(o.scale.y) / 2, Math.abs(o.scale.z) / 2],
      rotation: o.quaternion.toArray(),
    };
  }

  _pick(event) {
    if (this.gizmo.dragging || this.cameraMode !== 'orbit' || !this.volumeGroup.visible || !this._down) return;
    if (Math.hypot(event.clientX - this._down[0], event.clientY - this._down[1]) > 4) return;
    if (this.gizmo.axis !== null) return;
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1,
      -((event.clientY - rect.top) / rect.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, this.camera);
    const hits = ray.intersectObjects(this.volumes.map((v) => v.pick), false);
    if (hits.length) this.select(hits[0].object.userData.volume);
  }

  _disposeTree(root) {
    this.scene.remove(root);
    root.traverse((o) => {
      if (o.geometry) o.geometry.dispose();
      if (o.material) for (const m of [].concat(o.material)) m.dispose();
    });
  }

  // fraction of canvas pixels that are not the background (for tests and the status line)
  litFraction() {
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let lit = 0;
    for (let i = 0; i < px.length; i += 4) if (px[i] + px[i + 1] + px[i + 2] > 90) lit++;
    return lit / (w * h);
  }
}
