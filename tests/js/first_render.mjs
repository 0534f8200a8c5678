// Time to first render of the page's viewer: node first_render.mjs BASE_URL SCENE.glb RELOADS
// Upload once (timed from the click), then RELOADS reloads (the page restores the scene from
// localStorage; timed from navigation start). Prints {"upload": {...}, "reloads": [{...}]} with
// milliseconds: sceneRequested (the GLB fetch starts), sceneLoaded (parsed), firstRender.
import { launch } from './chromium.mjs';

const [base, sceneFile, reloads] = process.argv.slice(2);
const browser = await launch();
const out = { reloads: [], console_errors: [] };
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  page.on('console', (m) => { if (m.type() === 'error') out.console_errors.push(m.text()); });
  await page.goto(base + '/');
  await page.waitForFunction(() => window.probebakeReady === true);
  await page.setInputFiles('#scene-file', sceneFile);
  const clicked = await page.evaluate(() => performance.now());
  await page.click('#upload');
  await page.waitForFunction(() => window.probebakeTimings && window.probebakeTimings.firstRender, null, { timeout: 600000 });
  out.upload = { clicked, ...(await page.evaluate(() => window.probebakeTimings)) };
  out.renderer = await page.evaluate(() => { const gl = window.probebakeViewer.renderer.getContext(); return gl.getParameter(gl.RENDERER); });
  for (let i = 0; i < Number(reloads); i++) {
    await page.reload();
    await page.waitForFunction(() => window.probebakeTimings && window.probebakeTimings.firstRender, null, { timeout: 600000 });
    out.reloads.push(await page.evaluate(() => window.probebakeTimings));
  }
  out.lit_fraction = await page.evaluate(() => window.probebakeViewer.litFraction());
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(out));
