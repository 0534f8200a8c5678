// probebake -> three.js LightProbeGrid (WebGLRenderer). Usage:
//   import { loadProbeGrids } from './LightProbeGridLoader.js';
//   for (const grid of await loadProbeGrids('exports/threejs/')) scene.add(grid);
// The grids light every lit material (MeshStandardMaterial, MeshLambertMaterial, ...) with the
// baked irradiance; punctual lights' direct light stays with three.js's own lights.
import { ClampToEdgeWrapping, Data3DTexture, FloatType, LinearFilter, RGBAFormat } from 'three';
import { LightProbeGridWebGL } from 'three/addons/lighting/LightProbeGridWebGL.js';

// One grid from a volume entry of lightprobegrid.json and the .bin's ArrayBuffer.
export function makeProbeGrid(volume, buffer) {
  const [nx, ny, nz] = volume.resolution;
  const lo = volume.boundsMin, hi = volume.boundsMax;
  const grid = new LightProbeGridWebGL(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], nx, ny, nz);
  grid.position.set((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
  grid.updateBoundingBox();
  grid.priority = volume.priority || 0;
  grid.name = volume.name || '';
  const a = volume.atlas;
  const data = new Float32Array(buffer, a.byteOffset, a.byteLength / 4);
  const texture = new Data3DTexture(data, a.width, a.height, a.depth);
  texture.format = RGBAFormat;
  texture.type = FloatType;
  texture.minFilter = LinearFilter;
  texture.magFilter = LinearFilter;
  texture.wrapS = texture.wrapT = texture.wrapR = ClampToEdgeWrapping;
  texture.generateMipmaps = false;
  texture.unpackAlignment = 1;
  texture.needsUpdate = true;
  grid.texture = texture;
  return grid;
}

// All grids of an export folder (a URL ending in '/'); fetchOptions e.g. { headers: { Authorization } }.
export async function loadProbeGrids(baseUrl, fetchOptions = {}) {
  const base = new URL(baseUrl, globalThis.location ? globalThis.location.href : undefined);
  const get = async (name) => {
    const response = await fetch(new URL(name, base), fetchOptions);
    if (!response.ok) throw new Error(`${name}: HTTP ${response.status}`);
    return response;
  };
  const doc = await (await get('lightprobegrid.json')).json();
  const buffer = doc.buffer.byteLength > 0 ? await (await get(doc.buffer.uri)).arrayBuffer() : new ArrayBuffer(0);
  return doc.volumes.map((volume) => makeProbeGrid(volume, buffer));
}
