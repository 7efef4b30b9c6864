// The viewer page: pick or drop a model, choose the options, watch the job, orbit the
// result. It talks only to the public API (src/api.js); a finished job opens by its id,
// and the page's address (#job=ID) names the job it shows.
import * as api from './api.js';
import { bakeOptions, buildForm, inputFormats } from './options.js';
import { View } from './view.js';

const POLL_MS = 250;
const $ = (id) => document.getElementById(id);

const view = new View($('view'));
let readOptions = () => new URLSearchParams();
let formats = [];
let file = null;
let current = null;

function say(text, isError = false) {
  $('status').textContent = text;
  $('status').classList.toggle('error', isError);
}

function choose(picked) {
  file = picked ?? null;
  $('bake').disabled = !file;
  if (file) say(`${file.name} (${(file.size / 1e6).toFixed(2)} MB)`);
}

async function bake() {
  if (!file) return;
  $('bake').disabled = true;
  try {
    const created = await api.submit(file, readOptions(), formats);
    location.hash = `job=${created.id}`;
  } catch (e) {
    say(e.message, true);
    $('bake').disabled = false;
  }
}

/** Follows job `id` until it ends, then shows its result. */
async function follow(id) {
  current = id;
  $('job-id').value = id;
  $('cancel').disabled = false;
  try {
    for (;;) {
      const job = await api.job(id);
      if (current !== id) return;
      $('progress').value = job.progress ?? 0;
      say(`${job.status} ${Math.round((job.progress ?? 0) * 100)} %`);
      if (job.status === 'succeeded') return await show(id, job);
      if (job.status === 'failed' || job.status === 'cancelled') {
        return say(`${job.status}: ${job.error?.detail ?? job.error?.title ?? ''}`, true);
      }
      await new Promise((resolve) => setTimeout(resolve, POLL_MS));
    }
  } catch (e) {
    if (current === id) say(e.message, true);
  } finally {
    if (current === id) {
      $('cancel').disabled = true;
      $('bake').disabled = !file;
    }
  }
}

async function show(id, job) {
  const glb = await api.result(id);
  await view.load(glb, job.report);
  $('up').value = view.up;
  const points = job.report?.points ?? '?';
  const seconds = (job.report?.stages ?? []).reduce((s, stage) => s + (stage.seconds ?? 0), 0);
  say(`succeeded: ${points} points, ${job.report?.method ?? ''} on ${job.report?.device ?? ''}, ${seconds.toFixed(2)} s`);
  document.body.dataset.shown = id;
}

function openFromAddress() {
  const id = new URLSearchParams(location.hash.slice(1)).get('job');
  if (id && id !== current) follow(id);
}

async function start() {
  $('token').value = api.token();
  $('token').addEventListener('input', (e) => api.setToken(e.target.value.trim()));
  $('file').addEventListener('change', (e) => choose(e.target.files[0]));
  const drop = $('drop');
  drop.addEventListener('dragover', (e) => {
    e.preventDefault();
    drop.classList.add('over');
  });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('over');
    choose(e.dataTransfer.files[0]);
  });
  $('bake').addEventListener('click', bake);
  $('cancel').addEventListener('click', () => current && api.cancel(current).catch((e) => say(e.message, true)));
  $('open').addEventListener('click', () => {
    const id = $('job-id').value.trim();
    if (id) location.hash = `job=${id}`;
  });
  $('channel').addEventListener('change', (e) => view.setChannel(e.target.value));
  $('size').addEventListener('input', (e) => view.setSize(Number(e.target.value)));
  $('up').addEventListener('change', (e) => view.setUp(e.target.value));
  window.addEventListener('hashchange', openFromAddress);
  // Tests and curious users reach the view from the console.
  window.aobakeViewer = view;
  try {
    const doc = await api.openapi();
    readOptions = buildForm($('options'), bakeOptions(doc));
    formats = inputFormats(doc);
  } catch (e) {
    say(`the service's options could not be read: ${e.message}`, true);
  }
  document.body.dataset.ready = 'true';
  openFromAddress();
}

start();
