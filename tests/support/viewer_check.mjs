// Drives the viewer page (/viewer) in headless Chromium with playwright-core, as a user
// would: types the token, picks options, picks the model, bakes, watches the job, reads the
// canvas; then opens the finished job by id in a fresh tab. Prints one JSON report on stdout
// for tests/viewer.rs to judge.
//
//   node viewer_check.mjs BASE_URL MODEL CHROMIUM TOKEN
import { chromium } from 'playwright-core';

const [base, model, executablePath, token] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath,
  // WebGL without a GPU: Chromium's SwiftShader.
  args: ['--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
});
const report = { errors: [] };

/** A tab on the viewer whose bake submissions carry the service's test hook `pause`, so
 * the job stays `running` for a second and the page is seen following it. */
async function open() {
  const page = await browser.newPage({ viewport: { width: 640, height: 480 } });
  page.on('pageerror', (e) => report.errors.push(String(e)));
  // The browser logs every refused request; the refusal without the token is expected.
  page.on('console', (m) => {
    if (m.type() === 'error' && !m.text().includes('status of 401')) report.errors.push(m.text());
  });
  await page.route('**/v1/jobs?*', (route) => {
    const url = new URL(route.request().url());
    if (route.request().method() === 'POST') url.searchParams.set('test-hook', 'pause');
    return route.continue({ url: url.toString() });
  });
  await page.goto(`${base}/viewer`);
  await page.waitForSelector('body[data-ready=true]');
  return page;
}

/** Renders `channel` at disk size `size` and reads the canvas: the share of pixels that are
 * not background, and for points facing the camera, their AO and the luminance drawn there. */
function measure(page, channel, size) {
  return page.evaluate(([channel, size]) => {
    const v = window.aobakeViewer;
    v.setSize(size);
    v.setChannel(channel);
    const gl = v.renderer.getContext();
    const w = gl.drawingBufferWidth;
    const h = gl.drawingBufferHeight;
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const bg = [0x2b, 0x2f, 0x36];
    let covered = 0;
    for (let i = 0; i < w * h; i++) {
      const d = Math.abs(px[4 * i] - bg[0]) + Math.abs(px[4 * i + 1] - bg[1]) + Math.abs(px[4 * i + 2] - bg[2]);
      if (d > 12) covered++;
    }
    const g = v.points.geometry;
    const pos = g.attributes.position;
    const nrm = g.attributes.normal;
    const ao = g.attributes._ao;
    v.points.updateMatrixWorld();
    v.camera.updateMatrixWorld();
    const mv = v.camera.matrixWorldInverse.clone().multiply(v.points.matrixWorld).elements;
    const p = v.camera.projectionMatrix.elements;
    const aoAt = [];
    const luminance = [];
    const step = Math.max(1, Math.floor(pos.count / 4000));
    for (let i = 0; i < pos.count; i += step) {
      const [x, y, z] = [pos.getX(i), pos.getY(i), pos.getZ(i)];
      const vx = mv[0] * x + mv[4] * y + mv[8] * z + mv[12];
      const vy = mv[1] * x + mv[5] * y + mv[9] * z + mv[13];
      const vz = mv[2] * x + mv[6] * y + mv[10] * z + mv[14];
      // The view-space normal (the model matrix is a translation at most).
      const nz = mv[2] * nrm.getX(i) + mv[6] * nrm.getY(i) + mv[10] * nrm.getZ(i);
      if (nz < 0.6) continue;
      const cw = p[3] * vx + p[7] * vy + p[11] * vz + p[15];
      const sx = Math.floor((((p[0] * vx + p[8] * vz) / cw) * 0.5 + 0.5) * w);
      const sy = Math.floor((((p[5] * vy + p[9] * vz) / cw) * 0.5 + 0.5) * h);
      if (sx < 0 || sy < 0 || sx >= w || sy >= h) continue;
      const k = 4 * (sy * w + sx);
      aoAt.push(ao.getX(i));
      luminance.push((0.2126 * px[k] + 0.7152 * px[k + 1] + 0.0722 * px[k + 2]) / 255);
    }
    return { covered: covered / (w * h), ao: aoAt, luminance };
  }, [channel, size]);
}

try {
  const page = await open();
  // Without the token the service refuses the job, and the page says so.
  await page.selectOption('select[data-option=method]', 'horizon');
  await page.fill('input[data-option=points]', '20000');
  await page.setInputFiles('#file', model);
  await page.click('#bake');
  await page.waitForSelector('#status.error', { timeout: 30000 });
  report.without_token = await page.textContent('#status');

  await page.fill('#token', token);
  await page.click('#bake');
  report.saw_running = await page
    .waitForFunction(() => /^running \d+ %$/.test(document.getElementById('status').textContent), null, { timeout: 60000 })
    .then(() => true, () => false);
  await page.waitForSelector('body[data-shown]', { timeout: 180000 });
  report.status = await page.textContent('#status');
  report.job = await page.evaluate(() => new URLSearchParams(location.hash.slice(1)).get('job'));
  report.shown = await page.evaluate(() => document.body.dataset.shown);
  report.progress = await page.evaluate(() => document.getElementById('progress').value);
  report.baked = await measure(page, 'baked', 2.5);
  report.ao = await measure(page, 'ao', 2.5);
  report.input = await measure(page, 'input', 2.5);
  report.small = await measure(page, 'ao', 0.25);
  if (process.env.AOBAKE_VIEWER_SCREENSHOT) {
    await measure(page, 'baked', 2.5);
    await page.screenshot({ path: process.env.AOBAKE_VIEWER_SCREENSHOT });
  }
  await page.close();

  // A finished job, opened by its id in a new tab (with the token typed again: it lives
  // in the tab's session storage).
  const again = await open();
  await again.fill('#token', token);
  await again.fill('#job-id', report.job);
  await again.click('#open');
  await again.waitForSelector('body[data-shown]', { timeout: 60000 });
  report.reopened = await again.evaluate(() => document.body.dataset.shown);
  report.reopened_ao = await measure(again, 'ao', 2.5);
} catch (e) {
  report.errors.push(String(e));
}
await browser.close();
console.log(JSON.stringify(report));
