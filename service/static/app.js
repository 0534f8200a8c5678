// probebake web page: upload a scene, start an auto bake, follow its Server-Sent Events,
// show previews and offer the outputs. Requests go through fetch() so that an API key
// (Authorization: Bearer) works for every one of them, the event stream included.
"use strict";

const $ = (id) => document.getElementById(id);
let sceneSummary = null;
let currentBake = null;
let streamAbort = null;

const keyInput = $("api-key");
keyInput.value = localStorage.getItem("probebake-key") || "";
keyInput.addEventListener("change", () => localStorage.setItem("probebake-key", keyInput.value.trim()));

function headers(extra = {}) {
  const key = keyInput.value.trim();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

function show(el, text, isError = false) {
  el.textContent = text;
  el.classList.toggle("error", isError);
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: headers(options.headers || {}) });
  const type = response.headers.get("content-type") || "";
  const body = type.includes("json") ? await response.json() : null;
  if (!response.ok) {
    const detail = body && body.detail ? body.detail : { code: String(response.status), message: response.statusText };
    const err = new Error(`${detail.message} (${detail.code})`);
    err.status = response.status;
    throw err;
  }
  return { status: response.status, body };
}

function fmt(v) {
  return Array.isArray(v) ? `[${v.map((x) => (typeof x === "number" ? +x.toFixed(3) : fmt(x))).join(", ")}]` : String(v);
}

$("upload").addEventListener("click", async () => {
  const file = $("scene-file").files[0];
  const status = $("scene-status");
  if (!file) return show(status, "choose a .glb or .zip file first", true);
  const name = file.name.toLowerCase();
  const type = name.endsWith(".zip") ? "application/zip" : name.endsWith(".gltf") ? "model/gltf+json" : "model/gltf-binary";
  show(status, `uploading ${file.name} (${(file.size / 1e6).toFixed(2)} MB) ...`);
  try {
    const { status: code, body } = await api("/v1/scenes", { method: "POST", body: file, headers: { "Content-Type": type } });
    sceneSummary = body;
    show(status, code === 200 ? "already stored: " + body.id : "stored: " + body.id);
    const rows = [
      ["triangles", body.triangles], ["bounds", fmt(body.bounds)], ["lights", body.lights.length],
      ["materials", body.materials.map((m) => m.name).join(", ")], ["warnings", body.warnings.join("; ") || "none"],
    ];
    const table = $("scene-summary");
    table.innerHTML = "";
    for (const [k, v] of rows) {
      const tr = table.insertRow();
      tr.insertCell().textContent = k;
      tr.insertCell().textContent = v;
    }
    table.hidden = false;
    $("bake").disabled = false;
  } catch (e) {
    show(status, "upload failed: " + e.message, true);
  }
});

function frameCamera(bounds, fovY = 50) {
  // the whole scene from the front-right, above (renderer.preview.default_camera's framing)
  const [lo, hi] = bounds;
  const c = [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2);
  const radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-6);
  const dir = [0.55, 0.45, 1.0];
  const len = Math.hypot(...dir);
  const dist = (radius / Math.sin((fovY * Math.PI) / 360)) * 1.02;
  return { eye: c.map((v, i) => v + (dir[i] / len) * dist), target: c, up: [0, 1, 0], fov_y: fovY };
}

function insideCamera(bounds) {
  // from inside the bounds near the +Z side, looking at the -Z side: rooms seen from inside
  const [lo, hi] = bounds;
  const c = [0, 1, 2].map((i) => (lo[i] + hi[i]) / 2);
  const d = [0, 1, 2].map((i) => hi[i] - lo[i]);
  return { eye: [c[0], lo[1] + 0.6 * d[1], c[2] + 0.45 * d[2]], target: [c[0], lo[1] + 0.4 * d[1], lo[2]],
           up: [0, 1, 0], fov_y: 70 };
}

$("bake").addEventListener("click", async () => {
  if (!sceneSummary) return;
  const status = $("bake-status");
  $("downloads").innerHTML = "";
  $("previews").innerHTML = "";
  $("stats").hidden = true;
  $("warnings").innerHTML = "";
  $("warnings").hidden = true;
  const request = { scene_id: sceneSummary.id, volumes: "auto", preset: $("preset").value, cameras: [] };
  if ($("with-preview").checked) request.cameras.push(frameCamera(sceneSummary.bounds), insideCamera(sceneSummary.bounds));
  try {
    const { body } = await api("/v1/bakes", {
      method: "POST", body: JSON.stringify(request), headers: { "Content-Type": "application/json" },
    });
    currentBake = body;
    if (body.cached) show(status, "cache hit: this exact bake was done before");
    else show(status, `bake ${body.id} ${body.status}`);
    $("cancel").disabled = body.status !== "queued" && body.status !== "running";
    follow(body.id);
  } catch (e) {
    show(status, "bake request failed: " + e.message, true);
  }
});

$("cancel").addEventListener("click", async () => {
  if (!currentBake) return;
  try {
    await api(`/v1/bakes/${currentBake.id}`, { method: "DELETE" });
  } catch (e) {
    show($("bake-status"), "cancel failed: " + e.message, true);
  }
});

// Server-Sent Events over fetch (EventSource cannot send an Authorization header)
async function follow(id) {
  if (streamAbort) streamAbort.abort();
  streamAbort = new AbortController();
  const status = $("bake-status");
  try {
    const response = await fetch(`/v1/bakes/${id}/events`, { headers: headers(), signal: streamAbort.signal });
    if (!response.ok) throw new Error(`events: HTTP ${response.status}`);
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += decoder.decode(value, { stream: true });
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let event = "message";
        let data = "";
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) event = line.slice(6).trim();
          else if (line.startsWith("data:")) data += line.slice(5).trim();
        }
        if (!data) continue;
        const payload = JSON.parse(data);
        if (event === "progress") {
          $("bar").style.width = `${(100 * payload.progress).toFixed(1)}%`;
          show(status, `${payload.status}: ${payload.stage || ""} (${(100 * payload.progress).toFixed(0)}%)`);
        } else if (event === "end") {
          finished(payload);
          return;
        }
      }
    }
  } catch (e) {
    if (e.name !== "AbortError") show(status, "lost the event stream: " + e.message, true);
  }
}

async function blobUrl(path) {
  const response = await fetch(path, { headers: headers() });
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
  return URL.createObjectURL(await response.blob());
}

async function finished(bake) {
  currentBake = bake;
  $("cancel").disabled = true;
  const status = $("bake-status");
  if (bake.status !== "succeeded") {
    const why = bake.error ? `${bake.error.message} (${bake.error.code})` : bake.status;
    show(status, `bake ${bake.status}: ${why}`, bake.status === "failed");
    return;
  }
  $("bar").style.width = "100%";
  show(status, `bake succeeded${bake.cached ? " (cached)" : ""}`);
  const downloads = $("downloads");
  for (const [label, path, name] of [
    ["manifest.json", bake.links.manifest, "manifest.json"],
    ["probes.bin", bake.links.probes_bin, "probes.bin"],
    ["probes.npz", bake.links.probes_npz, "probes.npz"],
  ]) {
    const a = document.createElement("a");
    a.textContent = label;
    a.href = path;
    a.download = name;
    a.addEventListener("click", async (ev) => {
      if (!keyInput.value.trim()) return; // plain link works without a key
      ev.preventDefault();
      const url = await blobUrl(path);
      const tmp = document.createElement("a");
      tmp.href = url;
      tmp.download = name;
      tmp.click();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
    });
    downloads.appendChild(a);
  }
  for (const path of bake.links.previews) {
    try {
      const img = document.createElement("img");
      img.alt = "preview";
      img.src = await blobUrl(path);
      $("previews").appendChild(img);
    } catch (e) {
      show(status, "preview: " + e.message, true);
    }
  }
  const warnings = (bake.stats && bake.stats.warnings) || [];
  for (const w of warnings) {
    const li = document.createElement("li");
    li.textContent = "warning: " + (typeof w === "string" ? w : w.message);
    $("warnings").appendChild(li);
  }
  $("warnings").hidden = warnings.length === 0;
  if (bake.stats) {
    $("stats").textContent = JSON.stringify(bake.stats, null, 2);
    $("stats").hidden = false;
  }
}
