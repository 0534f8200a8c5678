// probebake web page: scenes (upload or pick a stored one), volumes edited in the 3D view, bake
// with exactly those volumes, follow progress (Server-Sent Events over fetch, so that an API key
// works), a bake list from GET /v1/bakes that survives a reload, results (downloads, server
// previews, stats) and the viewer lit by the bake's probes (viewer.js).
import { Viewer } from '/static/viewer.js';

const $ = (id) => document.getElementById(id);
const state = {
  scene: null,        // SceneListItem / SceneSummary of the current scene
  bake: null,         // BakePublic shown in Results
  following: null,    // id of the bake whose events we follow
  busy: { upload: false, bake: false },
  bakesOffset: 0,
  streamAbort: null,
  progress: null,     // {t0, p0}: where the ETA is measured from
  cacheHits: new Set(), // bakes a POST answered as a cache hit in this page (the record itself may be the original)
};
window.probebake = state;

// ---- helpers ---------------------------------------------------------------------------------------

const keyInput = $('api-key');
keyInput.value = localStorage.getItem('probebake-key') || '';
keyInput.addEventListener('change', () => { localStorage.setItem('probebake-key', keyInput.value.trim()); refreshAll(); });

function authHeaders(extra = {}) {
  const key = keyInput.value.trim();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

function show(el, text, kind = '') {
  el.textContent = text;
  el.classList.toggle('error', kind === 'error');
  el.classList.toggle('ok', kind === 'ok');
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: authHeaders(options.headers || {}) });
  const type = response.headers.get('content-type') || '';
  const body = type.includes('json') ? await response.json() : null;
  if (!response.ok) {
    const detail = body && body.detail && body.detail.message ? body.detail : { code: String(response.status), message: response.statusText };
    const err = new Error(`${detail.message} (${detail.code})`);
    err.status = response.status;
    throw err;
  }
  return { status: response.status, body, response };
}

async function fetchBinary(path) {
  const response = await fetch(path, { headers: authHeaders() });
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
  return response.arrayBuffer();
}

const num = (v, digits = 3) => (typeof v === 'number' ? +v.toFixed(digits) : v);
const fmtVec = (v) => `[${v.map((x) => num(x)).join(', ')}]`;
const fmtSeconds = (s) => (s < 90 ? `${Math.round(s)} s` : `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`);

function updateButtons() {
  const busy = state.busy.upload || state.busy.bake;
  $('upload').disabled = busy;
  $('scene-file').disabled = busy;
  $('scene-list').disabled = busy;
  $('bake').disabled = busy || !state.scene;
  $('add-volume').disabled = !state.scene || $('auto-volumes').checked;
  $('remove-volume').disabled = !viewer.selected || $('auto-volumes').checked;
  $('cancel').disabled = !(state.bake && ['queued', 'running'].includes(state.bake.status));
}

// ---- viewer ----------------------------------------------------------------------------------------

const viewer = new Viewer($('viewer'));
window.probebakeViewer = viewer;
viewer.addEventListener('firstrender', (e) => { window.probebakeTimings = { ...(window.probebakeTimings || {}), firstRender: e.detail }; });
$('camera-mode').addEventListener('change', (e) => viewer.setCameraMode(e.target.value));
$('probe-mode').addEventListener('change', (e) => { viewer.setProbeMode(e.target.value); $('legend').hidden = e.target.value !== 'state'; });
$('show-volumes').addEventListener('change', (e) => viewer.showVolumes(e.target.checked));
$('exposure').addEventListener('input', (e) => viewer.setExposure(+e.target.value));
$('frame').addEventListener('click', () => viewer.frame());

// ---- scenes ----------------------------------------------------------------------------------------

async function loadSceneList(selectId) {
  const { body } = await api('/v1/scenes?limit=100');
  const list = $('scene-list');
  list.innerHTML = '';
  const none = new Option(body.items.length ? '(choose)' : '(none yet)', '');
  list.add(none);
  for (const s of body.items) {
    const when = new Date(s.created_at * 1000).toLocaleString();
    list.add(new Option(`${s.id.slice(0, 10)}… ${s.triangles} triangles, ${when}`, s.id));
  }
  list.value = selectId || '';
  return body.items;
}

function summaryRows(s) {
  const emissive = s.materials.filter((m) => m.emissive.some((c) => c > 0)).length;
  const lights = s.lights.length ? `${s.lights.length} punctual (${s.lights.map((l) => l.kind).join(', ')})` : 'no punctual lights';
  return [
    ['id', s.id], ['triangles', s.triangles.toLocaleString()], ['bounds', `${fmtVec(s.bounds[0])} .. ${fmtVec(s.bounds[1])}`],
    ['light', `${lights}; ${emissive} emissive material${emissive === 1 ? '' : 's'}`],
    ['materials', s.materials.map((m) => m.name || '(unnamed)').join(', ') || 'none'],
    ['warnings', s.warnings.join('; ') || 'none'],
  ];
}

async function useScene(summary, entry) {
  state.scene = { ...summary, entry: entry || summary.entry };
  localStorage.setItem('probebake-scene', summary.id);
  const table = $('scene-summary');
  table.innerHTML = '';
  for (const [k, v] of summaryRows(summary)) {
    const tr = table.insertRow();
    tr.insertCell().textContent = k;
    const cell = tr.insertCell();
    cell.textContent = v;
    if (k === 'id') cell.className = 'hash';
  }
  table.hidden = false;
  viewer.clearVolumes();
  viewer.setProbeGrids(null);
  viewer.setProbes(null);
  addFittedVolume();
  updateButtons();
  const t0 = performance.now();
  show($('viewer-status'), 'loading the scene into the viewer ...');
  try {
    await viewer.loadModel(`/v1/scenes/${summary.id}/files/${encodeURIComponent(state.scene.entry).replace(/%2F/g, '/')}`, authHeaders());
    window.probebakeTimings = { ...(window.probebakeTimings || {}), sceneLoaded: performance.now(), sceneRequested: t0 };
    show($('viewer-status'), `scene: ${summary.triangles.toLocaleString()} triangles, loaded in ${((performance.now() - t0) / 1000).toFixed(2)} s; lit by a hemisphere light until a bake is shown`);
  } catch (e) {
    show($('viewer-status'), 'the viewer could not load the scene: ' + e.message, 'error');
  }
  await loadBakeList(true);
}

$('upload').addEventListener('click', async () => {
  const file = $('scene-file').files[0];
  const status = $('scene-status');
  if (!file) return show(status, 'choose a .glb or .zip file first', 'error');
  const type = file.name.toLowerCase().endsWith('.zip') ? 'application/zip' : 'model/gltf-binary';
  state.busy.upload = true;
  updateButtons();
  show(status, `uploading ${file.name} (${(file.size / 1e6).toFixed(2)} MB) ...`);
  try {
    const { status: code, body } = await api('/v1/scenes', { method: 'POST', body: file, headers: { 'Content-Type': type } });
    show(status, code === 200 ? 'already stored (same content)' : 'stored', 'ok');
    const items = await loadSceneList(body.id);
    const item = items.find((s) => s.id === body.id);
    await useScene(body, item ? item.entry : undefined);
  } catch (e) {
    show(status, 'upload failed: ' + e.message, 'error');
  } finally {
    state.busy.upload = false;
    updateButtons();
  }
});

$('scene-list').addEventListener('change', async (e) => {
  const id = e.target.value;
  if (!id) return;
  try {
    const { body } = await api('/v1/scenes?limit=100');
    const item = body.items.find((s) => s.id === id);
    if (item) { show($('scene-status'), 'stored scene', 'ok'); await useScene(item, item.entry); }
  } catch (err) {
    show($('scene-status'), 'could not open the scene: ' + err.message, 'error');
  }
});

// ---- volumes ---------------------------------------------------------------------------------------

let volumeCounter = 0;

function addFittedVolume(spec) {
  const [lo, hi] = state.scene.bounds;
  const size = [0, 1, 2].map((i) => Math.max(hi[i] - lo[i], 1e-3));
  const base = spec || {
    name: `volume${volumeCounter}`,
    center: [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2),
    half_extents: size.map((s) => s * 0.45),
    rotation: [0, 0, 0, 1],
    resolution: size.map((s) => Math.max(2, Math.min(8, Math.round((8 * s) / Math.max(...size))))),
    priority: 0,
    blend_distance: 0,
  };
  volumeCounter++;
  const entry = viewer.addVolume(toBox(base));
  viewer.select(entry);
  renderVolumeList();
  return entry;
}

// any VolumeSpec form (min/max or center/half_extents; resolution or spacing) -> the page's form
function toBox(spec) {
  const out = { name: spec.name || `volume${volumeCounter}`, priority: spec.priority || 0, blend_distance: spec.blend_distance || 0 };
  if (spec.min && spec.max) {
    out.center = spec.min.map((v, i) => (v + spec.max[i]) / 2);
    out.half_extents = spec.min.map((v, i) => (spec.max[i] - v) / 2);
  } else {
    out.center = spec.center;
    out.half_extents = spec.half_extents;
  }
  out.rotation = spec.rotation || [0, 0, 0, 1];
  if (spec.spacing) out.spacing = spec.spacing;
  else out.resolution = spec.resolution || [4, 4, 4];
  return out;
}

function volumeSpec(entry) {
  const box = viewer.boxOf(entry);
  const s = entry.spec;
  const spec = { name: s.name, ...box, priority: s.priority || 0, blend_distance: s.blend_distance || 0 };
  if (s.spacing) spec.spacing = s.spacing; else spec.resolution = s.resolution;
  return spec;
}

function renderVolumeList() {
  const list = $('volume-list');
  list.innerHTML = '';
  viewer.volumes.forEach((entry, i) => {
    const li = document.createElement('li');
    const b = document.createElement('button');
    b.type = 'button';
    const s = entry.spec;
    b.textContent = `${s.name}: ${s.spacing ? `spacing ${s.spacing} m` : s.resolution.join('×')}`;
    b.className = entry === viewer.selected ? 'vol selected' : 'vol';
    b.dataset.index = i;
    b.addEventListener('click', () => viewer.select(entry));
    li.appendChild(b);
    list.appendChild(li);
  });
  fillVolumeFields();
  updateButtons();
}

function fillVolumeFields() {
  const entry = viewer.selected;
  $('volume-fields').disabled = !entry || $('auto-volumes').checked;
  if (!entry) { $('vol-box').textContent = ''; return; }
  const s = entry.spec;
  $('vol-name').value = s.name;
  $('vol-sizing').value = s.spacing ? 'spacing' : 'resolution';
  $('vol-resolution').hidden = !!s.spacing;
  $('vol-spacing').hidden = !s.spacing;
  const res = s.resolution || [4, 4, 4];
  $('vol-nx').value = res[0]; $('vol-ny').value = res[1]; $('vol-nz').value = res[2];
  $('vol-spacing').value = s.spacing || '';
  $('vol-priority').value = s.priority || 0;
  $('vol-blend').value = s.blend_distance || 0;
  const box = viewer.boxOf(entry);
  $('vol-box').textContent = `centre ${fmtVec(box.center)}, size ${fmtVec(box.half_extents.map((h) => 2 * h))} m`;
}

function readVolumeFields() {
  const entry = viewer.selected;
  if (!entry) return;
  const s = entry.spec;
  s.name = $('vol-name').value.trim() || s.name;
  if ($('vol-sizing').value === 'spacing') {
    const v = parseFloat($('vol-spacing').value);
    s.spacing = v > 0 ? v : (s.spacing || 0.5);
    delete s.resolution;
  } else {
    s.resolution = ['vol-nx', 'vol-ny', 'vol-nz'].map((id) => Math.max(2, Math.round(+$(id).value || 2)));
    delete s.spacing;
  }
  s.priority = Math.round(+$('vol-priority').value || 0);
  s.blend_distance = Math.max(0, +$('vol-blend').value || 0);
  renderVolumeList();
}

for (const id of ['vol-name', 'vol-nx', 'vol-ny', 'vol-nz', 'vol-spacing', 'vol-priority', 'vol-blend', 'vol-sizing']) {
  $(id).addEventListener('change', readVolumeFields);
}
viewer.addEventListener('select', () => renderVolumeList());
viewer.addEventListener('volumechange', () => fillVolumeFields());
$('add-volume').addEventListener('click', () => addFittedVolume());
$('remove-volume').addEventListener('click', () => { if (viewer.selected) { viewer.removeVolume(viewer.selected); renderVolumeList(); } });
$('auto-volumes').addEventListener('change', (e) => {
  viewer.showVolumes(!e.target.checked && $('show-volumes').checked);
  fillVolumeFields();
  updateButtons();
});
for (const b of document.querySelectorAll('button.mode')) {
  b.addEventListener('click', () => {
    for (const o of document.querySelectorAll('button.mode')) o.classList.toggle('active', o === b);
    viewer.setGizmoMode(b.dataset.mode);
  });
}

// ---- bake ------------------------------------------------------------------------------------------

// the sky controls -> settings.environment (renderer/environment.py's forms); a colour picker is
// sRGB-encoded, radiance is linear: the picked colour is linearised, then scaled by the intensity
function srgbToLinear(c) { return c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4); }

function readSky() {
  const kind = $('sky-kind').value;
  const intensity = Number($('sky-intensity').value || 1);
  if (!(intensity >= 0)) throw new Error('sky intensity must be a number >= 0');
  if (kind === 'color') {
    const hex = $('sky-color').value;
    const rgb = [1, 3, 5].map((i) => srgbToLinear(parseInt(hex.slice(i, i + 2), 16) / 255) * intensity);
    return { color: rgb.map((x) => Math.round(x * 1e6) / 1e6) };
  }
  const rotation = Number($('sky-rotation').value || 0);
  if (kind === 'image') {
    const name = $('sky-image').value.trim();
    if (!name) throw new Error('sky: name the .hdr or .exr image inside the uploaded zip');
    return { image: name, intensity, rotation_deg: rotation };
  }
  if (kind === 'from_scene') return { from_scene: true, intensity, rotation_deg: rotation };
  return null;
}

function showSkyFields() {
  const kind = $('sky-kind').value;
  for (const el of document.querySelectorAll('fieldset.sky label[class]')) {
    el.hidden = !el.classList.contains('sky-' + kind);
  }
}

function readSettings() {
  const settings = {};
  for (const el of document.querySelectorAll('[data-setting]')) {
    const key = el.dataset.setting;
    if (el.type === 'checkbox') { if (el.checked) settings[key] = true; } else if (el.value !== '') {
      settings[key] = el.type === 'number' ? Number(el.value) : el.value;
    }
  }
  const sky = readSky();
  if (sky) settings.environment = sky;
  const extra = $('settings-json').value.trim();
  if (extra) {
    let doc;
    try { doc = JSON.parse(extra); } catch (e) { throw new Error('more settings: not valid JSON (' + e.message + ')'); }
    if (!doc || typeof doc !== 'object' || Array.isArray(doc)) throw new Error('more settings: must be a JSON object');
    Object.assign(settings, doc);
  }
  return settings;
}

function frameCamera(bounds, fovY = 50) {
  const [lo, hi] = bounds;
  const c = [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2);
  const radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-6);
  const dir = [0.55, 0.45, 1.0];
  const len = Math.hypot(...dir);
  const dist = (radius / Math.sin((fovY * Math.PI) / 360)) * 1.02;
  return { eye: c.map((v, i) => v + (dir[i] / len) * dist), target: c, up: [0, 1, 0], fov_y: fovY };
}

function viewerCamera() {
  const cam = viewer.camera;
  const dir = cam.getWorldDirection(cam.position.clone());
  const eye = cam.position.toArray();
  return { eye, target: eye.map((v, i) => v + dir.getComponent(i)), up: [0, 1, 0], fov_y: cam.fov };
}

$('sky-kind').addEventListener('change', showSkyFields);
showSkyFields();

$('bake').addEventListener('click', async () => {
  if (!state.scene) return;
  const status = $('bake-status');
  let request;
  try {
    const volumes = $('auto-volumes').checked ? 'auto' : viewer.volumes.map(volumeSpec);
    if (volumes !== 'auto' && volumes.length === 0) throw new Error('add a volume, or tick "auto"');
    request = { scene_id: state.scene.id, volumes, preset: $('preset').value, settings: readSettings(), cameras: [] };
  } catch (e) {
    return show(status, e.message, 'error');
  }
  if ($('with-preview').checked) request.cameras.push(viewerCamera(), frameCamera(state.scene.bounds));
  state.busy.bake = true;
  updateButtons();
  show(status, 'sending the bake ...');
  try {
    const { body } = await api('/v1/bakes', { method: 'POST', body: JSON.stringify(request), headers: { 'Content-Type': 'application/json' } });
    localStorage.setItem('probebake-bake', body.id);
    if (body.cached) state.cacheHits.add(body.id);
    await loadBakeList(true);
    if (body.cached) {
      show(status, `cache hit: bake ${body.id.slice(0, 8)} reuses an identical earlier bake`, 'ok');
      await showBake(body);
      state.busy.bake = false;
    } else {
      state.bake = body;
      follow(body.id);
    }
  } catch (e) {
    show(status, 'bake request failed: ' + e.message, 'error');
    state.busy.bake = false;
  }
  updateButtons();
});

$('cancel').addEventListener('click', async () => {
  if (!state.bake) return;
  $('cancel').disabled = true;
  try {
    await api(`/v1/bakes/${state.bake.id}`, { method: 'DELETE' });
    show($('bake-status'), 'cancel requested: the bake stops at its next batch');
  } catch (e) {
    show($('bake-status'), 'cancel failed: ' + e.message, 'error');
  }
});

// bake.py's stage ranges (fractions of the whole bake), for the sub-stage percentage
const STAGES = { plan: [0, 0.05], cache: [0.05, 0.1], direct: [0.1, 0.2], transport: [0.2, 0.3], capture: [0.3, 0.95],
  write: [0.95, 0.97], preview: [0.97, 1.0] };

function progressLine(p, now) {
  const stage = p.stage || p.status;
  const [main, sub] = stage.split(/:\s*/, 2);
  const range = STAGES[main];
  let text = `${p.status}: ${main}`;
  if (sub) text += ` — ${sub}`;
  if (range && p.status === 'running') {
    const within = Math.min(Math.max((p.progress - range[0]) / (range[1] - range[0]), 0), 1);
    text += ` ${(100 * within).toFixed(0)}%`;
  }
  text += ` · overall ${(100 * p.progress).toFixed(0)}%`;
  const track = state.progress;
  if (track && p.status === 'running' && p.progress > track.p0 + 0.01) {
    const rate = (p.progress - track.p0) / ((now - track.t0) / 1000);
    if (rate > 0) text += ` · about ${fmtSeconds((1 - p.progress) / rate)} left`;
  }
  return text;
}

// Server-Sent Events over fetch (EventSource cannot send an Authorization header)
async function follow(id) {
  if (state.streamAbort) state.streamAbort.abort();
  const abort = new AbortController();
  state.streamAbort = abort;
  state.following = id;
  state.busy.bake = true;
  state.progress = null;
  updateButtons();
  const status = $('bake-status');
  try {
    const response = await fetch(`/v1/bakes/${id}/events`, { headers: authHeaders(), signal: abort.signal });
    if (!response.ok) throw new Error(`events: HTTP ${response.status}`);
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffer = '';
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += decoder.decode(value, { stream: true });
      let cut;
      while ((cut = buffer.indexOf('\n\n')) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let event = 'message';
        let data = '';
        for (const line of block.split('\n')) {
          if (line.startsWith('event:')) event = line.slice(6).trim();
          else if (line.startsWith('data:')) data += line.slice(5).trim();
        }
        if (!data) continue;
        const payload = JSON.parse(data);
        if (event === 'progress') {
          const now = performance.now();
          if (!state.progress && payload.status === 'running') state.progress = { t0: now, p0: payload.progress };
          if (state.bake && state.bake.id === id) state.bake.status = payload.status;
          $('bar').style.width = `${(100 * payload.progress).toFixed(1)}%`;
          show(status, progressLine(payload, now));
          updateButtons();
        } else if (event === 'end') {
          await finished(payload);
          return;
        }
      }
    }
  } catch (e) {
    if (e.name !== 'AbortError') show(status, 'lost the event stream: ' + e.message, 'error');
  } finally {
    if (state.following === id) { state.busy.bake = false; state.following = null; updateButtons(); }
  }
}

async function finished(bake) {
  state.busy.bake = false;
  state.following = null;
  const status = $('bake-status');
  await loadBakeList(true);
  if (bake.status !== 'succeeded') {
    state.bake = bake;
    const why = bake.error ? `${bake.error.message} (${bake.error.code})` : bake.status;
    show(status, `bake ${bake.status}: ${why}`, bake.status === 'failed' ? 'error' : '');
    updateButtons();
    return;
  }
  $('bar').style.width = '100%';
  const seconds = bake.started_at && bake.finished_at ? (new Date(bake.finished_at) - new Date(bake.started_at)) / 1000 : null;
  show(status, bake.cached ? 'cache hit: reused an identical earlier bake' : `bake succeeded${seconds !== null ? ` in ${fmtSeconds(seconds)}` : ''}`, 'ok');
  await showBake(bake);
}

// ---- bake list -------------------------------------------------------------------------------------

async function loadBakeList(reset = false) {
  if (reset) state.bakesOffset = 0;
  const list = $('bake-list');
  const query = state.scene ? `&scene_id=${state.scene.id}` : '';
  let body;
  try {
    ({ body } = await api(`/v1/bakes?limit=10&offset=${state.bakesOffset}${query}`));
  } catch (e) {
    show($('bake-status'), 'could not list bakes: ' + e.message, 'error');
    return;
  }
  if (reset) list.innerHTML = '';
  for (const b of body.items) {
    const li = document.createElement('li');
    const button = document.createElement('button');
    button.type = 'button';
    button.className = `bake-item ${b.status}${state.bake && state.bake.id === b.id ? ' selected' : ''}`;
    button.dataset.id = b.id;
    const when = new Date(b.created_at).toLocaleTimeString();
    const vols = b.volumes === 'auto' ? 'auto' : `${b.volumes.length} volume${b.volumes.length === 1 ? '' : 's'}`;
    button.innerHTML = '';
    const badge = document.createElement('span');
    badge.className = `badge ${b.status}`;
    badge.textContent = b.status;
    button.append(badge, ` ${when} · ${b.preset} · ${vols}`);
    if (b.cached || state.cacheHits.has(b.id)) {
      const c = document.createElement('span');
      c.className = 'badge cached';
      c.textContent = 'cache hit';
      button.append(' ', c);
    }
    button.addEventListener('click', () => openBake(b.id));
    li.appendChild(button);
    list.appendChild(li);
  }
  state.bakesOffset += body.items.length;
  $('more-bakes').hidden = !body.next;
}

$('more-bakes').addEventListener('click', () => loadBakeList(false));

async function openBake(id) {
  try {
    const { body } = await api(`/v1/bakes/${id}`);
    localStorage.setItem('probebake-bake', id);
    state.bake = body;
    if (body.volumes !== 'auto') {
      viewer.clearVolumes();
      for (const spec of body.volumes) viewer.addVolume(toBox(spec));
      viewer.select(null);
      $('auto-volumes').checked = false;
    } else {
      $('auto-volumes').checked = true;
    }
    $('preset').value = body.preset;
    renderVolumeList();
    if (['queued', 'running'].includes(body.status)) {
      show($('bake-status'), `bake ${id.slice(0, 8)} ${body.status}`);
      follow(id);
    } else {
      await finished(body);
    }
  } catch (e) {
    show($('bake-status'), 'could not open the bake: ' + e.message, 'error');
  }
}

// ---- results ---------------------------------------------------------------------------------------

const DOWNLOADS = [
  ['manifest.json', (b) => b.links.manifest], ['probes.bin', (b) => b.links.probes_bin], ['probes.npz', (b) => b.links.probes_npz],
  ['stats.json', (b) => `${b.links.self}/stats.json`],
  ['three.js (zip)', (b) => `${b.links.self}/exports/threejs.zip`], ['Bevy (zip)', (b) => `${b.links.self}/exports/bevy.zip`],
  ['glTF (zip)', (b) => `${b.links.self}/exports/gltf.zip`],
];

function downloadLink(label, path, name) {
  const a = document.createElement('a');
  a.textContent = label;
  a.href = path;
  a.download = name;
  a.addEventListener('click', async (ev) => {
    if (!keyInput.value.trim()) return; // a plain link works without a key
    ev.preventDefault();
    try {
      const url = URL.createObjectURL(new Blob([await fetchBinary(path)]));
      const tmp = document.createElement('a');
      tmp.href = url;
      tmp.download = name;
      tmp.click();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
    } catch (e) {
      show($('bake-status'), 'download failed: ' + e.message, 'error');
    }
  });
  return a;
}

async function showPreviews(bake) {
  const box = $('previews');
  box.innerHTML = '';
  const view = $('preview-view').value;
  $('preview-controls').hidden = bake.links.previews.length === 0;
  for (const path of bake.links.previews) {
    try {
      const img = document.createElement('img');
      img.alt = `server preview (${view})`;
      img.src = URL.createObjectURL(new Blob([await fetchBinary(`${path}?view=${view}`)], { type: 'image/png' }));
      box.appendChild(img);
    } catch (e) {
      const p = document.createElement('p');
      p.className = 'hint';
      p.textContent = `preview (${view}): ${e.message}`;
      box.appendChild(p);
    }
  }
}
$('preview-view').addEventListener('change', () => { if (state.bake && state.bake.status === 'succeeded') showPreviews(state.bake); });

function statsTables(stats) {
  const root = $('stats');
  root.innerHTML = '';
  if (!stats) return;
  const table = (title, rows) => {
    if (!rows.length) return;
    const h = document.createElement('h3');
    h.textContent = title;
    const t = document.createElement('table');
    for (const [k, v] of rows) { const tr = t.insertRow(); tr.insertCell().textContent = k; tr.insertCell().textContent = v; }
    root.append(h, t);
  };
  const counts = stats.probe_states || {};
  table('probes', Object.entries(counts).map(([k, v]) => [k, String(v)]));
  const timings = stats.timings || {};
  table('time per stage (s)', Object.entries(timings).map(([k, v]) => [k, String(num(v, 2))]));
  const t = stats.transport || {};
  const rows = [];
  if ('bounces' in t) rows.push(['bounces', String(t.bounces)]);
  if ('last_relative_change' in t) rows.push(['last relative change', Number(t.last_relative_change).toExponential(2)]);
  if (Array.isArray(stats.skipped_volumes) && stats.skipped_volumes.length) rows.push(['skipped volumes', JSON.stringify(stats.skipped_volumes)]);
  table('light transport', rows);
}

// manifest.json + probes.bin -> per-volume positions, states and SH, through the glTF accessors
function accessorArray(manifest, bin, name) {
  const acc = manifest.accessors.find((a) => a.name === name);
  if (!acc) return null;
  const view = manifest.bufferViews[acc.bufferView];
  const Type = { 5126: Float32Array, 5121: Uint8Array, 5125: Uint32Array }[acc.componentType];
  return new Type(bin, view.byteOffset, view.byteLength / Type.BYTES_PER_ELEMENT);
}

async function loadProbes(bake) {
  const base = bake.links.self;
  const [{ body: manifest }, bin] = await Promise.all([api(bake.links.manifest), fetchBinary(bake.links.probes_bin)]);
  const volumes = [];
  const count = (manifest.volumes || []).length || manifest.accessors.filter((a) => /^v\d+_sh$/.test(a.name)).length;
  for (let i = 0; i < count; i++) {
    const positions = accessorArray(manifest, bin, `v${i}_positions`);
    const stateArr = accessorArray(manifest, bin, `v${i}_state`);
    const sh = accessorArray(manifest, bin, `v${i}_sh`);
    const res = accessorArray(manifest, bin, `v${i}_resolution`);
    const half = accessorArray(manifest, bin, `v${i}_half_extents`);
    if (!positions || !stateArr || !sh) continue;
    const lambda = accessorArray(manifest, bin, `v${i}_sh_window`);
    const band = [0, 1, 1, 1, 2, 2, 2, 2, 2];
    // the deringing window our sampler applies: band l scaled by 1 / (1 + lambda l^2 (l+1)^2)
    const window = lambda ? (p, k) => 1 / (1 + lambda[p] * (band[k] * (band[k] + 1)) ** 2) : null;
    let radius = 0.05;
    if (res && half) radius = Math.min(...[0, 1, 2].map((k) => (2 * half[k]) / Math.max(res[k] - 1, 1))) * 0.12;
    volumes.push({ positions, state: stateArr, sh, radius, window });
  }
  viewer.setProbes({ volumes });
  const [{ body: grid }, gridBin] = await Promise.all([
    api(`${base}/exports/threejs/lightprobegrid.json`),
    fetchBinary(`${base}/exports/threejs/lightprobegrid.bin`),
  ]);
  viewer.setProbeGrids(grid, gridBin);
  const skipped = grid.skipped.length ? `; ${grid.skipped.length} rotated volume(s) not lit (three.js grids are axis-aligned)` : '';
  show($('viewer-status'), `lit by the bake's probes through three.js LightProbeGrid (${grid.volumes.length} grid${grid.volumes.length === 1 ? '' : 's'})${skipped}`);
}

async function showBake(bake) {
  state.bake = bake;
  $('results-empty').hidden = true;
  const downloads = $('downloads');
  downloads.innerHTML = '';
  for (const [label, pathOf] of DOWNLOADS) {
    const path = pathOf(bake);
    downloads.appendChild(downloadLink(label, path, `${bake.id}-${path.split('/').pop()}`));
  }
  const warnings = (bake.stats && bake.stats.warnings) || [];
  $('warnings').innerHTML = '';
  for (const w of warnings) {
    const li = document.createElement('li');
    li.textContent = 'warning: ' + (typeof w === 'string' ? w : w.message);
    $('warnings').appendChild(li);
  }
  $('warnings').hidden = warnings.length === 0;
  statsTables(bake.stats);
  for (const el of document.querySelectorAll('.bake-item')) el.classList.toggle('selected', el.dataset.id === bake.id);
  updateButtons();
  await Promise.all([
    showPreviews(bake),
    loadProbes(bake).catch((e) => show($('viewer-status'), 'could not light the view from the probes: ' + e.message, 'error')),
  ]);
  window.probebakeShown = bake.id;
}

// ---- start -----------------------------------------------------------------------------------------

async function refreshAll() {
  try {
    const items = await loadSceneList(localStorage.getItem('probebake-scene'));
    const remembered = items.find((s) => s.id === localStorage.getItem('probebake-scene'));
    if (remembered) {
      await useScene(remembered, remembered.entry);
      const bakeId = localStorage.getItem('probebake-bake');
      if (bakeId) {
        const { body } = await api(`/v1/bakes/${bakeId}`).catch(() => ({ body: null }));
        if (body && body.scene_id === remembered.id) await openBake(bakeId);
      }
    } else {
      await loadBakeList(true);
    }
  } catch (e) {
    show($('scene-status'), e.status === 401 ? 'this service needs an API key (above)' : 'could not list scenes: ' + e.message, 'error');
  }
  updateButtons();
}

window.probebakeReady = true;
updateButtons();
refreshAll();
