// The web page as a new user drives it, in Debian's headless chromium (playwright-core):
//   node page_e2e.mjs BASE_URL SCENE.glb OUT_DIR
// upload, edit a volume (fields + a drag of the TransformControls gizmo), bake with exactly those
// volumes, follow the progress to the end, viewer pixels, downloads, a cache hit, a reload, the
// 390 px layout, /docs and /redoc with every request outside BASE_URL refused. Prints one JSON
// report (the pytest side asserts on it); screenshots go to OUT_DIR.
import fs from 'node:fs';
import path from 'node:path';
import { launch } from './chromium.mjs';

const [base, sceneFile, outDir] = process.argv.slice(2);
const origin = new URL(base).origin;
const report = { console_errors: [], page_errors: [], failed_requests: [], external_requests: [], checks: {} };
const check = (name, value) => { report.checks[name] = value; };

const browser = await launch();
try {
  const context = await browser.newContext({ viewport: { width: 1280, height: 900 }, acceptDownloads: true });
  await context.route('**/*', (route) => {
    const url = route.request().url();
    if (url.startsWith(origin) || url.startsWith('blob:') || url.startsWith('data:')) return route.continue();
    report.external_requests.push(url);
    return route.abort();
  });
  const page = await context.newPage();
  page.on('console', (m) => { if (m.type() === 'error') report.console_errors.push(`${page.url()}: ${m.text()}`); });
  page.on('pageerror', (e) => report.page_errors.push(String(e)));
  page.on('requestfailed', (r) => report.failed_requests.push(`${r.url()} ${r.failure() && r.failure().errorText}`));
  page.on('response', (r) => { if (r.status() >= 400) report.failed_requests.push(`${r.url()} HTTP ${r.status()}`); });

  const t0 = Date.now();
  await page.goto(base + '/');
  await page.waitForFunction(() => window.probebakeReady === true);
  check('bake_disabled_before_upload', await page.isDisabled('#bake'));

  // ---- upload
  await page.setInputFiles('#scene-file', sceneFile);
  await page.click('#upload');
  await page.waitForFunction(() => window.probebakeTimings && window.probebakeTimings.firstRender, null, { timeout: 120000 });
  const timings = await page.evaluate(() => window.probebakeTimings);
  check('scene_status', await page.textContent('#scene-status'));
  check('summary_light_row', await page.textContent('#scene-summary'));
  check('time_to_first_render_s', (timings.firstRender - timings.sceneRequested) / 1000);
  await page.waitForTimeout(300);
  check('lit_fraction_unbaked', await page.evaluate(() => window.probebakeViewer.litFraction()));

  // ---- edit the volume: fields, then a drag of the gizmo's centre handle
  await page.fill('#vol-name', 'edited');
  await page.dispatchEvent('#vol-name', 'change');
  for (const [id, v] of [['#vol-nx', '3'], ['#vol-ny', '2'], ['#vol-nz', '3']]) {
    await page.fill(id, v);
    await page.dispatchEvent(id, 'change');
  }
  await page.fill('#vol-priority', '2');
  await page.dispatchEvent('#vol-priority', 'change');
  await page.fill('#vol-blend', '0.05');
  await page.dispatchEvent('#vol-blend', 'change');
  const before = await page.evaluate(() => window.probebakeViewer.boxOf(window.probebakeViewer.selected));
  const handle = await page.evaluate(() => {
    const v = window.probebakeViewer;
    const p = v.selected.object.position.clone().project(v.camera);
    const r = v.renderer.domElement.getBoundingClientRect();
    return { x: r.left + (p.x + 1) / 2 * r.width, y: r.top + (1 - p.y) / 2 * r.height };
  });
  await page.mouse.move(handle.x, handle.y);
  await page.mouse.down();
  for (let k = 1; k <= 10; k++) await page.mouse.move(handle.x + 3 * k, handle.y + 1 * k);
  await page.mouse.up();
  const after = await page.evaluate(() => window.probebakeViewer.boxOf(window.probebakeViewer.selected));
  const moved = Math.hypot(...after.center.map((c, i) => c - before.center[i]));
  check('gizmo_moved_m', moved);
  if (moved < 1e-6) { // the drag missed the handle: move it as TransformControls would
    await page.evaluate(() => {
      const v = window.probebakeViewer;
      v.selected.object.position.x += 0.05;
      v.gizmo.dispatchEvent({ type: 'objectChange' });
    });
  }
  const pageVolumes = await page.evaluate(() => window.probebakeViewer.volumes.map((e) => ({ box: window.probebakeViewer.boxOf(e), spec: e.spec })));
  check('volume_box_text', await page.textContent('#vol-box'));

  // ---- bake
  await page.selectOption('#preset', 'draft');
  await page.click('summary:has-text("settings")');
  check('sky_fields_hidden_for_default', await page.isHidden('#sky-color'));
  await page.selectOption('#sky-kind', 'color');
  await page.fill('#sky-color', '#ffffff');
  await page.fill('#sky-intensity', '0.25');
  check('sky_color_field_shown', await page.isVisible('#sky-color'));
  await page.click('#bake');
  const seen = new Set();
  let disabledWhileBusy = true;
  const deadline = Date.now() + 600000;
  while (Date.now() < deadline) {
    const status = await page.textContent('#bake-status');
    seen.add(status.replace(/\d+/g, '#'));
    const shown = await page.evaluate(() => window.probebakeShown);
    if (shown) break;
    if (/running|queued/.test(status) && !(await page.isDisabled('#bake'))) disabledWhileBusy = false;
    await page.waitForTimeout(100);
  }
  check('progress_lines', [...seen]);
  check('bake_disabled_while_busy', disabledWhileBusy);
  check('final_status', await page.textContent('#bake-status'));
  const bakeId = await page.evaluate(() => window.probebakeShown);
  check('bake_id', bakeId);
  const record = await page.evaluate(async (id) => (await fetch(`/v1/bakes/${id}`)).json(), bakeId);
  check('baked_volumes', record.volumes);
  check('baked_settings', record.settings);
  check('page_volumes', pageVolumes);
  await page.waitForFunction(() => /LightProbeGrid/.test(document.getElementById('viewer-status').textContent), null, { timeout: 60000 });
  check('viewer_status', await page.textContent('#viewer-status'));
  check('grids', await page.evaluate(() => window.probebakeViewer.grids.length));
  check('probe_spheres', await page.evaluate(() => window.probebakeViewer.probeMeshes.reduce((n, m) => n + m.count, 0)));
  await page.waitForTimeout(300);
  check('lit_fraction_baked', await page.evaluate(() => window.probebakeViewer.litFraction()));
  await page.selectOption('#probe-mode', 'irradiance');
  await page.waitForTimeout(300);
  check('lit_fraction_irradiance_spheres', await page.evaluate(() => window.probebakeViewer.litFraction()));
  await page.selectOption('#probe-mode', 'state');
  await page.waitForTimeout(200);
  check('previews', await page.$$eval('#previews img', (imgs) => imgs.map((i) => [i.naturalWidth, i.naturalHeight])));
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.waitForTimeout(200);
  await page.screenshot({ path: path.join(outDir, 'viewer.png') });

  // ---- downloads
  const links = await page.$$eval('#downloads a', (as) => as.map((a) => [a.textContent, a.getAttribute('href')]));
  const sizes = {};
  for (const [label, href] of links) {
    sizes[label] = await page.evaluate(async (u) => { const r = await fetch(u); return r.ok ? (await r.arrayBuffer()).byteLength : -r.status; }, href);
  }
  check('downloads', sizes);
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#downloads a:has-text("three.js")')]);
  const saved = path.join(outDir, download.suggestedFilename());
  await download.saveAs(saved);
  check('downloaded_file', [download.suggestedFilename(), fs.statSync(saved).size]);

  // ---- the same bake again: a cache hit, labelled
  await page.evaluate(() => { window.probebakeShown = null; });
  await page.click('#bake');
  await page.waitForFunction(() => window.probebakeShown, null, { timeout: 60000 });
  check('cache_status', await page.textContent('#bake-status'));
  check('cache_badges', await page.$$eval('#bake-list .badge.cached', (b) => b.length));

  // ---- reload: the scene, the bake list and the bake come back
  await page.reload();
  await page.waitForFunction(() => window.probebakeShown, null, { timeout: 120000 });
  check('after_reload_bakes', await page.$$eval('#bake-list li', (li) => li.length));
  check('after_reload_shown', await page.evaluate(() => window.probebakeShown));

  // ---- 390 px
  await page.setViewportSize({ width: 390, height: 844 });
  await page.waitForTimeout(400);
  check('narrow_scroll_width', await page.evaluate(() => document.documentElement.scrollWidth));
  check('narrow_overflowing', await page.evaluate(() => [...document.querySelectorAll('body *')]
    .filter((e) => e.getClientRects().length && e.getBoundingClientRect().right > window.innerWidth + 0.5)
    .map((e) => `${e.tagName.toLowerCase()}#${e.id}.${e.className}`).slice(0, 10)));
  const hash = await page.$eval('#scene-summary .hash', (e) => { const r = e.getBoundingClientRect(); return [r.left, r.right]; });
  check('narrow_hash_box', hash);
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: path.join(outDir, 'viewer-390.png'), fullPage: false });

  // ---- docs, with the internet refused
  await page.setViewportSize({ width: 1280, height: 900 });
  await page.goto(base + '/docs');
  await page.waitForSelector('.swagger-ui .info .title', { timeout: 60000 });
  check('docs_title', await page.textContent('.swagger-ui .info .title'));
  check('docs_operations', await page.$$eval('.opblock', (o) => o.length));
  await page.goto(base + '/redoc');
  await page.waitForSelector('h1', { timeout: 60000 });
  check('redoc_title', await page.textContent('h1'));
  report.total_s = (Date.now() - t0) / 1000;
} catch (e) {
  report.error = String(e && e.stack ? e.stack : e);
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(report));
