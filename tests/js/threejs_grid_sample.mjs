// three.js's own LightProbeGrid (WebGLRenderer, the pinned `three` package) sampling a probebake
// threejs export in headless Chromium: node threejs_grid_sample.mjs EXPORT_DIR QUERY.json
// QUERY.json: {"volume": k, "points": [[x,y,z]...], "normals": [[x,y,z]...]}; prints
// {"irradiance": [[r,g,b]...], "renderer": "..."}: three.js's getLightProbeGridIrradiance (the
// GLSL the grid lights materials with), fed by the grid's own uniforms (boundingBox,
// resolution, its Data3DTexture atlas) through a lights: true ShaderMaterial.
import fs from 'node:fs';
import path from 'node:path';
import { launch, ROOT, serveLocal } from './chromium.mjs';

const [exportDir, queryFile] = process.argv.slice(2);
const query = JSON.parse(fs.readFileSync(queryFile, 'utf8'));

const html = `<!doctype html><html><head><script type="importmap">
{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}
</script></head><body><script type="module">
import * as THREE from 'three';
import { loadProbeGrids } from '/export/LightProbeGridLoader.js';
window.sample = async (q) => {
  const grids = await loadProbeGrids('/export/');
  const grid = grids[q.volume];
  const n = q.points.length;
  const width = Math.min(n, 1024), height = Math.ceil(n / width);
  const pack = (rows) => {
    const a = new Float32Array(width * height * 4);
    rows.forEach((v, i) => a.set([v[0], v[1], v[2], 1], 4 * i));
    const t = new THREE.DataTexture(a, width, height, THREE.RGBAFormat, THREE.FloatType);
    t.needsUpdate = true;
    return t;
  };
  const renderer = new THREE.WebGLRenderer({ antialias: false });
  const target = new THREE.WebGLRenderTarget(width, height, { type: THREE.FloatType, depthBuffer: false });
  const material = new THREE.ShaderMaterial({
    lights: true,
    uniforms: THREE.UniformsUtils.merge([THREE.UniformsLib.lights, { points: { value: null }, normals: { value: null } }]),
    vertexShader: 'void main() { gl_Position = vec4(position.xy, 0.0, 1.0); }',
    fragmentShader: \`
      #include <common>
      #include <lightprobes_pars_fragment>
      uniform highp sampler2D points;
      uniform highp sampler2D normals;
      void main() {
        ivec2 c = ivec2(gl_FragCoord.xy);
        vec3 p = texelFetch(points, c, 0).xyz;
        vec3 nrm = normalize(texelFetch(normals, c, 0).xyz);
        gl_FragColor = vec4(getLightProbeGridIrradiance(probesSH[0], probesMin[0], probesMax[0], probesResolution[0], p, nrm), 1.0);
      }\`,
  });
  material.uniforms.points.value = pack(q.points);
  material.uniforms.normals.value = pack(q.normals);
  const mesh = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), material);
  mesh.frustumCulled = false;
  const scene = new THREE.Scene();
  scene.add(grid);
  scene.add(mesh);
  renderer.setRenderTarget(target);
  renderer.render(scene, new THREE.Camera());
  const out = new Float32Array(width * height * 4);
  renderer.readRenderTargetPixels(target, 0, 0, width, height, out);
  const gl = renderer.getContext();
  const rows = [];
  for (let i = 0; i < n; i++) rows.push([out[4 * i], out[4 * i + 1], out[4 * i + 2]]);
  return { irradiance: rows, renderer: gl.getParameter(gl.RENDERER), error: gl.getError() };
};
window.ready = true;
</script></body></html>`;

const browser = await launch();
try {
  const page = await browser.newPage();
  const errors = [];
  page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
  page.on('pageerror', (e) => errors.push(String(e)));
  await serveLocal(page, { '/three/': path.join(ROOT, 'node_modules', 'three'), '/export/': path.resolve(exportDir) }, html);
  await page.goto('http://probebake.test/');
  await page.waitForFunction(() => window.ready === true, null, { timeout: 60000 });
  const result = await page.evaluate((q) => window.sample(q), query);
  result.console_errors = errors;
  process.stdout.write(JSON.stringify(result));
} finally {
  await browser.close();
}
