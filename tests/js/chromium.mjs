// Debian's chromium driven by playwright-core (never a downloaded browser), and a request router
// that serves local folders under http://probebake.test/ so that pages load nothing from the net.
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

export const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..', '..');
export const CHROMIUM = process.env.PROBEBAKE_CHROMIUM || '/usr/bin/chromium';
export const FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking',
  '--disable-component-update', '--no-first-run'];

export async function launch() {
  return chromium.launch({ executablePath: CHROMIUM, args: FLAGS, headless: true });
}

const TYPES = { '.js': 'text/javascript', '.mjs': 'text/javascript', '.json': 'application/json',
  '.html': 'text/html', '.bin': 'application/octet-stream' };

// mounts: { '/prefix/': '/local/dir' }; anything else is aborted (no network).
export async function serveLocal(page, mounts, html) {
  await page.route('**/*', async (route) => {
    const url = new URL(route.request().url());
    if (url.host !== 'probebake.test') return route.abort();
    if (url.pathname === '/' && html) return route.fulfill({ body: html, contentType: 'text/html' });
    for (const [prefix, dir] of Object.entries(mounts)) {
      if (url.pathname.startsWith(prefix)) {
        const file = path.join(dir, decodeURIComponent(url.pathname.slice(prefix.length)));
        if (!file.startsWith(dir) || !fs.existsSync(file)) return route.fulfill({ status: 404, body: 'missing' });
        return route.fulfill({ body: fs.readFileSync(file), contentType: TYPES[path.extname(file)] || 'application/octet-stream' });
      }
    }
    return route.fulfill({ status: 404, body: 'missing' });
  });
}
