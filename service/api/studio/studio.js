// Semantic Bodies Studio: one page over the public API (GET /model, POST /bodies, /clips, animation
// jobs). Everything the controls show (names, units, ranges, the mean body, rigs, solvers, sex/age)
// comes from GET /model at run time. The view renders on demand (a frame per change, or per tick
// while an animation plays) so an idle page costs nothing. Every API call goes through api.js
// (the header's API key, when given, as `Authorization: Bearer`; downloads fetched with it).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { KeyError, api, apiKey, fetchOk, problemError, saveWithKey, setApiKey } from './api.js';

const DEBOUNCE_MS = 40; // while a slider moves; its release sends at once
const POLL_MS = 150; // animation job progress
const GLB = 'model/gltf-binary';
const $ = (id) => document.getElementById(id);

const state = {
  model: null, rows: new Map(), extra: new Map(), abort: null, timer: null, inflightKey: null,
  drawnKey: null, releaseAt: null, latencies: [], lastRequest: null, body: null, bodyId: null,
  mixer: null, action: null, playing: false, frameQueued: false, afterDraw: [], drawn: 0, lastTick: 0, timings: [],
};
window.studio = { state, ready: false, requestSpec };

// ---------------------------------------------------------------- the 3D view

const canvas = $('view');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1d2330);
const camera = new THREE.PerspectiveCamera(35, 1, 0.05, 50);
camera.position.set(0, 1.0, 4.4);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.92, 0);
controls.update();
controls.addEventListener('change', requestRender);
scene.add(new THREE.HemisphereLight(0xffffff, 0x445066, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 2.2);
sun.position.set(1.5, 3, 2.5);
scene.add(sun);
scene.add(new THREE.GridHelper(4, 20, 0x6a7587, 0x3b4452));
const skin = new THREE.MeshStandardMaterial({ color: 0xd9a184, roughness: 0.75 });
const ruler = new THREE.Group();
scene.add(ruler);
const RULER_X = -0.5;
const loader = new GLTFLoader();

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
  requestRender();
}
new ResizeObserver(resize).observe(canvas.parentElement);

function requestRender() {
  if (!state.frameQueued) { state.frameQueued = true; requestAnimationFrame(frame); }
}

function frame(t) {
  state.frameQueued = false;
  const dt = Math.min((t - state.lastTick) / 1000, 0.1);
  state.lastTick = t;
  if (state.mixer && state.playing) {
    state.mixer.update(dt);
    showTime();
    requestRender();
  }
  renderer.render(scene, camera);
  placeRulerLabel();
  state.drawn += 1;
  const done = state.afterDraw.splice(0);
  if (done.length) requestAnimationFrame(() => done.forEach((f) => f(performance.now()))); // once presented
}

function setRuler(heightCm) {
  ruler.clear();
  const h = heightCm / 100;
  const points = [new THREE.Vector3(RULER_X, 0, 0), new THREE.Vector3(RULER_X, h, 0)];
  for (let cm = 0; cm <= heightCm; cm += 10) {
    const y = cm / 100, w = cm % 50 === 0 ? 0.06 : 0.03;
    points.push(new THREE.Vector3(RULER_X, y, 0), new THREE.Vector3(RULER_X + w, y, 0));
  }
  points.push(new THREE.Vector3(RULER_X - 0.05, h, 0), new THREE.Vector3(0.25, h, 0));
  const geometry = new THREE.BufferGeometry().setFromPoints(points);
  ruler.add(new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: 0x6fd3ff })));
  ruler.userData = { top: new THREE.Vector3(RULER_X - 0.06, h, 0), text: `${heightCm.toFixed(1)} cm` };
}

function placeRulerLabel() {
  const label = $('ruler-label');
  if (!ruler.userData.top) return;
  const p = ruler.userData.top.clone().project(camera);
  label.style.left = `${((p.x + 1) / 2) * canvas.clientWidth}px`;
  label.style.top = `${((1 - p.y) / 2) * canvas.clientHeight}px`;
  label.textContent = ruler.userData.text;
}

function replaceBody(object) {
  if (state.body) {
    scene.remove(state.body);
    state.body.traverse((o) => o.geometry?.dispose());
  }
  object.traverse((o) => { if (o.isMesh) o.material = skin; });
  state.body = object;
  scene.add(object);
}

// ---------------------------------------------------------------- controls

const pretty = (name) => name.replaceAll('_', ' ');

function addRow(parent, { name, unit, min, max, mean, description }, send) {
  const id = `m-${name}`;
  const row = document.createElement('div');
  row.className = 'row is-free';
  row.innerHTML = `<label class="name" for="${id}"></label>
    <label class="free"><input type="checkbox" name="${name}-free" checked> free</label>
    <input type="range" id="${id}" name="${name}" aria-describedby="${id}-out">
    <input type="number" name="${name}-value">
    <output id="${id}-out" for="${id}" data-achieved="${name}"></output>
    <div class="warning" id="${id}-warning" role="alert"></div>`;
  row.querySelector('label.name').textContent = `${pretty(name)} (${unit})`;
  row.title = description || '';
  const [free, range, number] = row.querySelectorAll('input');
  number.setAttribute('aria-label', `${pretty(name)} in ${unit}`);
  // 0.1 steps inside the API's range (a step counts from `min`, so the ends are rounded inwards)
  const lo = Math.ceil(min * 10 - 1e-6) / 10, hi = Math.floor(max * 10 + 1e-6) / 10;
  for (const input of [range, number]) Object.assign(input, { min: lo, max: hi, step: 0.1, value: mean.toFixed(1) });
  const fix = () => { free.checked = false; row.classList.remove('is-free'); };
  range.addEventListener('input', () => { number.value = range.value; fix(); send(false); });
  range.addEventListener('change', () => send(true));
  number.addEventListener('change', () => {
    const v = Math.min(hi, Math.max(lo, Number(number.value)));
    number.value = range.value = v.toFixed(1);
    fix();
    send(true);
  });
  free.addEventListener('change', () => { row.classList.toggle('is-free', free.checked); send(true); });
  parent.append(row);
  const entry = { row, free, range, number, unit, out: row.querySelector('output'),
                  warning: row.querySelector('.warning'),
                  value: () => (free.checked ? null : Number(range.value)),
                  set(v) { const on = v !== null && v !== undefined; free.checked = !on; row.classList.toggle('is-free', !on);
                           if (on) range.value = number.value = Number(v).toFixed(1); } };
  return entry;
}

// `GET /model` lists the request's conditions: {"sex": {"values": [...]}, "age": {"unit", "min", "max"}}
// (empty for a model trained on scans, which has neither).
function sexChoices(model) {
  return model.conditions?.sex?.values ?? null;
}

function ageRange(model) {
  const a = model.conditions?.age;
  return a && 'min' in a && 'max' in a ? a : null;
}

function addExtras(model) {
  const fieldset = $('measurements');
  const choices = sexChoices(model);
  if (choices) {
    const label = document.createElement('label');
    label.className = 'row';
    label.textContent = 'Sex ';
    const select = document.createElement('select');
    select.name = 'sex';
    select.add(new Option('free', ''));
    for (const c of choices) select.add(new Option(String(c), String(c)));
    select.addEventListener('change', () => send(true));
    label.append(select);
    fieldset.append(label);
    state.extra.set('sex', { value: () => select.value || null, set: (v) => { select.value = v ?? ''; } });
  }
  const age = ageRange(model);
  if (age) {
    const mean = age.mean ?? age.default ?? (age.min + age.max) / 2;
    state.extra.set('age', addRow(fieldset, { name: 'age', unit: age.unit ?? 'years', min: age.min, max: age.max,
                                              mean, description: age.description ?? 'age' }, send));
  }
}

function fillSelect(select, values, chosen) {
  for (const v of values) select.add(new Option(v, v, v === chosen, v === chosen));
}

function buildControls(model, clips) {
  fillSelect($('rig'), model.rigs, model.default_rig);
  fillSelect($('solver'), model.solvers, model.default_solver);
  $('rig').addEventListener('change', () => send(true));
  $('solver').addEventListener('change', () => send(true));
  const fieldset = $('measurements');
  for (const m of model.measurements) state.rows.set(m.name, addRow(fieldset, m, send));
  addExtras(model);
  for (const c of clips) $('clip').add(new Option(`${c.name} (${c.duration_s.toFixed(1)} s)`, c.id));
  $('clip').addEventListener('change', () => { if ($('clip').value) animate({ clip: $('clip').value }); });
  $('bvh').addEventListener('change', () => { if ($('bvh').files[0]) animate({ file: $('bvh').files[0] }); });
  $('reset').addEventListener('click', () => { for (const r of state.rows.values()) r.set(null); send(true); });
  $('play').addEventListener('click', () => setPlaying(!state.playing));
  $('timeline').addEventListener('input', () => {
    setPlaying(false);
    state.action.time = Number($('timeline').value);
    state.mixer.update(0);
    showTime();
    requestRender();
  });
}

// ---------------------------------------------------------------- bodies

function requestSpec() {
  const measurements = {};
  for (const [name, row] of state.rows) { const v = row.value(); if (v !== null) measurements[name] = v; }
  const spec = { measurements, rig: $('rig').value, solver: $('solver').value };
  for (const [name, control] of state.extra) { const v = control.value(); if (v !== null) spec[name] = v; }
  return spec;
}

function send(immediate) {
  clearTimeout(state.timer);
  if (!immediate) { state.timer = setTimeout(update, DEBOUNCE_MS); return; }
  state.releaseAt = performance.now();
  update();
}

function showError(error) {
  $('key-form').classList.toggle('needs-key', error instanceof KeyError);
  if (error instanceof KeyError) $('api-key').focus();
  showStatus(error.message, true);
}

function useKey() {
  const key = $('api-key').value.trim();
  setApiKey(key);
  $('key-form').classList.remove('needs-key');
  if (!window.studio.ready) { begin(); return; }
  state.drawnKey = null; // redraw with the key
  update();
}

// A download link cannot carry a header: with a key, the file is fetched and saved from a blob.
function download(event) {
  const link = event.target.closest('a[href]');
  if (!link || !apiKey()) return;
  event.preventDefault();
  saveWithKey(link).catch(showError);
}

async function update() {
  const spec = requestSpec();
  const key = JSON.stringify(spec);
  if (key === state.inflightKey) return; // that request is on its way: its drawing ends the latency
  if (key === state.drawnKey && !state.mixer) { noteLatency(key, performance.now()); return; }
  state.abort?.abort();
  const ctrl = new AbortController();
  Object.assign(state, { abort: ctrl, inflightKey: key, lastRequest: spec });
  const post = (accept) => fetchOk('/bodies', { method: 'POST', body: key, signal: ctrl.signal,
                                                headers: { 'Content-Type': 'application/json', Accept: accept } });
  try {
    const t0 = performance.now();
    const glb = await post(GLB);
    const achieved = JSON.parse(glb.headers.get('X-Body-Achieved'));
    const data = await glb.arrayBuffer();
    const t1 = performance.now();
    const gltf = await loader.parseAsync(data, '');
    if (ctrl.signal.aborted) return;
    const t2 = performance.now();
    stopAnimation();
    replaceBody(gltf.scene);
    setRuler(achieved.height);
    setBodyId(glb.headers.get('X-Body-Id'));
    state.drawnKey = key;
    state.afterDraw.push((t) => noteLatency(key, t));
    frame(performance.now()); // draw now rather than at the next animation frame
    state.timings.push({ fetch: t1 - t0, parse: t2 - t1, draw: performance.now() - t2 });
    // the numbers after the drawing: the GLB does not wait behind the JSON on the server
    showNumbers(await (await post('application/json')).json(), spec);
  } catch (error) {
    if (error.name !== 'AbortError') showError(error);
  } finally {
    if (state.abort === ctrl) state.inflightKey = null;
  }
}

function noteLatency(key, t) {
  if (key !== state.drawnKey) return;
  if (state.releaseAt === null) { showStatus(`body ${state.bodyId.slice(0, 12)}... drawn`); return; }
  const ms = t - state.releaseAt;
  state.releaseAt = null;
  state.latencies.push(ms);
  showStatus(`body ${state.bodyId.slice(0, 12)}... drawn ${ms.toFixed(0)} ms after the change`);
}

function showNumbers(body, spec) {
  const fmt = (v) => (v === undefined ? '-' : v.toFixed(1));
  const unmet = new Map(body.warnings.map((w) => [w.split(' ')[0], w]));
  for (const [name, row] of state.rows) {
    const asked = spec.measurements[name];
    row.out.textContent = asked === undefined ? `achieved ${fmt(body.achieved[name])} ${row.unit} (free)`
      : `requested ${fmt(asked)}, achieved ${fmt(body.achieved[name])} ${row.unit}`;
    if (asked === undefined && body.achieved[name] !== undefined) row.range.value = row.number.value = fmt(body.achieved[name]);
    row.warning.textContent = unmet.has(name) ? `warning: ${unmet.get(name)}` : '';
  }
  const others = body.warnings.filter((w) => !state.rows.has(w.split(' ')[0]));
  if (others.length) showStatus(others.join('; '), true);
  $('view').dataset.achievedHeight = body.achieved.height;
}

function setBodyId(id) {
  state.bodyId = id;
  $('view').dataset.bodyId = id;
  const links = $('glb-links');
  links.replaceChildren(...state.model.rigs.map((rig) => {
    const a = document.createElement('a');
    Object.assign(a, { className: 'button', href: `/bodies/${id}.glb?rig=${rig}`, textContent: `GLB (${rig})`,
                       download: `body-${id.slice(0, 12)}-${rig}.glb` });
    a.dataset.rig = rig;
    return a;
  }));
  Object.assign($('json-link'), { href: `/bodies/${id}`, download: `body-${id.slice(0, 12)}.json` });
  const url = new URL(window.location.href);
  url.search = `?body=${encodeURIComponent(id)}`;
  window.history.replaceState(null, '', url);
  $('share').value = url.href;
}

async function openShared(id) {
  const body = await (await fetchOk(`/bodies/${encodeURIComponent(id)}`)).json();
  for (const [name, row] of state.rows) row.set(body.requested[name] ?? null);
  $('rig').value = body.rig;
  $('solver').value = body.solver;
  for (const [name, control] of state.extra) control.set(body[name] ?? null);
}

// ---------------------------------------------------------------- animation

function stopAnimation() {
  state.mixer?.stopAllAction();
  Object.assign(state, { mixer: null, action: null, playing: false });
  $('player').hidden = true;
  $('anim-link').hidden = true;
}

function setPlaying(on) {
  state.playing = on;
  $('play').textContent = on ? 'Pause' : 'Play';
  $('play').setAttribute('aria-label', on ? 'Pause' : 'Play');
  state.lastTick = performance.now();
  requestRender();
}

function showTime() {
  $('timeline').value = state.action.time;
  $('time').textContent = `${state.action.time.toFixed(2)} s`;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

async function startJob({ clip, file }) {
  const url = `/bodies/${state.bodyId}/animations`;
  const inPlace = $('in-place').checked;
  if (clip) {
    return fetchOk(url, { method: 'POST', headers: { 'Content-Type': 'application/json' },
                          body: JSON.stringify({ clip, in_place: inPlace, format: 'glb' }) });
  }
  const form = new FormData();
  form.append('file', file, file.name);
  form.append('in_place', String(inPlace));
  form.append('format', 'glb');
  return fetchOk(url, { method: 'POST', body: form });
}

async function animate(source) {
  const progress = $('progress');
  try {
    progress.hidden = false;
    progress.value = 0;
    showStatus(`animating with ${source.clip ?? source.file.name}...`);
    let job = await (await startJob(source)).json();
    while (job.status === 'queued' || job.status === 'running') {
      progress.value = job.progress;
      await sleep(POLL_MS);
      job = await (await fetchOk(job.links.self)).json();
    }
    if (job.status !== 'done') throw new Error(job.error?.detail ?? `the job was ${job.status}`);
    progress.value = 1;
    const gltf = await loader.parseAsync(await (await fetchOk(job.links.result)).arrayBuffer(), '');
    showAnimation(gltf, job, source.clip ?? source.file.name);
  } catch (error) {
    showError(error);
  }
}

function showAnimation(gltf, job, name) {
  stopAnimation();
  replaceBody(gltf.scene);
  state.mixer = new THREE.AnimationMixer(gltf.scene);
  state.action = state.mixer.clipAction(gltf.animations[0]).play();
  state.drawnKey = null; // the static body is gone: the next change redraws it
  $('timeline').max = gltf.animations[0].duration;
  $('player').hidden = false;
  Object.assign($('anim-link'), { href: job.links.result, hidden: false, download: `animation-${job.job_id}.glb` });
  $('view').dataset.animation = job.job_id;
  showStatus(`playing ${name} (${gltf.animations[0].duration.toFixed(1)} s)`);
  setPlaying(true);
}

// ---------------------------------------------------------------- start

function showStatus(text, error = false) {
  $('status').textContent = text;
  $('status').classList.toggle('error', error);
}

async function loadModel() {
  for (;;) {
    const response = await api('/model');
    if (response.ok) return response.json();
    if (response.status !== 503) throw await problemError(response);
    await sleep(500); // the model is still loading
  }
}

// Run again after a 401 once a key is given: the controls are built once.
async function start() {
  if (!state.model) {
    const model = await loadModel();
    const { clips } = await (await fetchOk('/clips')).json();
    state.model = model;
    buildControls(model, clips);
    const shared = new URLSearchParams(window.location.search).get('body');
    if (shared) await openShared(shared);
  }
  showStatus('drawing the body...');
  await update();
  window.studio.ready = state.drawnKey !== null;
}

let starting = null; // one start at a time (a key may be given while the model still loads)

function begin() {
  starting ??= start().catch((e) => showError(e instanceof KeyError ? e : new Error(`cannot start: ${e.message}`)))
    .finally(() => { starting = null; });
}

$('api-key').value = apiKey();
$('key-form').addEventListener('submit', useKey);
$('downloads').addEventListener('click', download);
begin();
