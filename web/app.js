// The mendcell dashboard (issue #8). Plain ES modules, no build step: the
// daemon serves these files from the binary. Views are hash routes
// (#/cell, #/jobs, #/new, #/jobs/<id>, #/login), so reloading any page works
// without server-side routes. Live data comes over the WebSocket
// (/api/v1/events); REST fills each page when it opens.
import { JobViewer, decodeDisplay, heatGradientCss } from '/assets/viewer.js';

const $ = (sel, root = document) => root.querySelector(sel);
const view = $('#view');

// ---------- helpers ----------
function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else if (k === 'class') el.className = v;
    else if (k === 'text') el.textContent = v;
    else el.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}
const fmt = (v, digits = 3) => (typeof v === 'number' && Number.isFinite(v) ? v.toFixed(digits) : '—');
const esc = (s) => String(s);

function age(iso) {
  const s = Math.max(0, (Date.now() - Date.parse(iso)) / 1000);
  if (!Number.isFinite(s)) return '—';
  if (s < 60) return `${Math.floor(s)} s ago`;
  if (s < 3600) return `${Math.floor(s / 60)} min ago`;
  if (s < 86400) return `${Math.floor(s / 3600)} h ago`;
  return `${Math.floor(s / 86400)} d ago`;
}
function duration(s) {
  if (!Number.isFinite(s)) return '—';
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(1)} min`;
  return `${(s / 3600).toFixed(2)} h`;
}
function bytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1 << 20) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / (1 << 20)).toFixed(1)} MiB`;
}
function stateClass(state) {
  const name = state.split(':')[0];
  return { failed: 'bad', aborted: 'bad', interrupted: 'warn', awaiting_approval: 'warn', paused: 'warn',
    running: 'info', printed: 'ok' }[name] ?? '';
}
const badge = (text, cls = '') => h('span', { class: `badge ${cls}`, text });

// ---------- errors: every API error is shown with its code and message ----------
export class ApiError extends Error {
  constructor(status, code, message) { super(message); this.status = status; this.code = code; }
}
function showError(what, err) {
  const box = $('#errors');
  const code = err instanceof ApiError ? ` (${err.status} ${err.code})` : '';
  const el = h('div', { class: 'error', 'data-testid': 'error' },
    h('b', { text: `${what} failed${code}:` }), h('span', { text: err.message }),
    h('button', { type: 'button', onclick: () => el.remove(), text: 'Dismiss' }));
  box.append(el);
  while (box.children.length > 4) box.firstChild.remove();
}
function notice(text) {
  const box = $('#notices');
  const el = h('div', { class: 'notice' }, h('span', { text }),
    h('button', { type: 'button', onclick: () => el.remove(), text: 'OK' }));
  box.append(el);
  while (box.children.length > 3) box.firstChild.remove();
}

async function api(method, path, body, opts = {}) {
  const init = { method, credentials: 'same-origin', headers: {} };
  if (body instanceof FormData) init.body = body;
  else if (body !== undefined) { init.body = JSON.stringify(body); init.headers['content-type'] = 'application/json'; }
  let res;
  try { res = await fetch(path, init); } catch (e) {
    throw new ApiError(0, 'network', `the daemon cannot be reached (${e.message}); check the cell's network`);
  }
  if (!res.ok) {
    let code = 'http', message = `${res.status} ${res.statusText}`;
    try { const j = await res.json(); code = j.error?.code ?? code; message = j.error?.message ?? message; } catch { /* not JSON */ }
    if (res.status === 401 && !opts.noRedirect) { session.clear(); go('#/login'); }
    throw new ApiError(res.status, code, message);
  }
  if (opts.raw) return res;
  if (res.status === 204) return null;
  return res.json();
}

// ---------- session: the cookie is HttpOnly; who and role are kept for the UI
// (localStorage, so a second tab shares the login the cookie already carries) ----------
const session = {
  get() { try { return JSON.parse(localStorage.getItem('mendcell.user')); } catch { return null; } },
  set(u) { localStorage.setItem('mendcell.user', JSON.stringify(u)); },
  clear() { localStorage.removeItem('mendcell.user'); },
  canOperate() { const u = this.get(); return !!u && (u.role === 'operator' || u.role === 'admin'); },
};

function applyRole() {
  const u = session.get();
  $('#nav').hidden = !u;
  $('#cellbar').hidden = !u;
  $('#estop').hidden = !u;
  $('#who').textContent = u ? `${u.name} · ${u.role}` : '';
  for (const el of document.querySelectorAll('[data-needs="operator"]')) el.hidden = !session.canOperate();
}

// ---------- live feed ----------
const live = {
  ws: null, topics: new Set(['jobs', 'cell']), handlers: new Set(), retry: 500, snapshot: null,
  connect() {
    if (this.ws || !session.get()) return;
    const proto = location.protocol === 'https:' ? 'wss' : 'ws';
    const ws = new WebSocket(`${proto}://${location.host}/api/v1/events?topics=${[...this.topics].join(',')}`);
    this.ws = ws;
    ws.onopen = () => { this.retry = 500; setLive(true); };
    ws.onmessage = (m) => {
      let ev; try { ev = JSON.parse(m.data); } catch { return; }
      if (ev.type === 'cell_status') takeSnapshot(ev.snapshot);
      if (ev.type === 'fault') showError(`${ev.device} fault`, new Error(ev.message));
      if (ev.type === 'e_stop') notice(`E-stop pressed by ${ev.by}`);
      if (ev.type === 'error') showError('Live feed', new Error(ev.error?.message ?? 'error'));
      for (const f of this.handlers) f(ev);
    };
    ws.onclose = (e) => {
      this.ws = null; setLive(false);
      if (!session.get()) return;
      if (e.code === 4000) notice('The live feed fell behind and reconnected; the page was refreshed.');
      setTimeout(() => { this.connect(); if (e.code === 4000) route(); }, this.retry);
      this.retry = Math.min(this.retry * 2, 10000);
    };
  },
  subscribe(topic) {
    this.topics.add(topic);
    if (this.ws?.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify({ subscribe: [topic] }));
  },
  unsubscribe(topic) {
    if (topic === 'jobs' || topic === 'cell') return;
    this.topics.delete(topic);
    if (this.ws?.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify({ unsubscribe: [topic] }));
  },
  close() { if (this.ws) { this.ws.onclose = null; this.ws.close(); this.ws = null; } },
};
function setLive(on) { document.body.dataset.live = on ? 'on' : 'off'; }

// Snapshots come over two paths (REST on page load, WebSocket at 10 Hz); the
// newest by its own clock wins, so a slow REST answer never undoes a live one.
function takeSnapshot(s) {
  if (!s) return false;
  if (live.snapshot && (s.time_ms ?? 0) < (live.snapshot.time_ms ?? 0)) return false;
  live.snapshot = s;
  updateCellBar(s);
  return true;
}

function updateCellBar(s) {
  if (!s) return;
  const m = s.motion ?? {}, t = s.torch ?? {}, p = m.position ?? {};
  const st = $('#cellbar-state');
  st.textContent = s.estop ? 'E-STOP latched' : (m.connected ? m.state : 'motion disconnected');
  st.className = `badge ${s.estop ? 'bad' : m.state === 'running' ? 'info' : m.state === 'alarm' ? 'bad' : ''}`;
  $('#cellbar-pos').textContent = `X ${fmt(p.x, 2)}  Y ${fmt(p.y, 2)}  Z ${fmt(p.z, 2)}  A ${fmt(p.a, 1)}°  B ${fmt(p.b, 1)}°`;
  const arc = $('#cellbar-arc');
  arc.textContent = t.arc ? 'ARC ON' : 'arc off';
  arc.className = `badge ${t.arc ? 'on' : ''}`;
}

// ---------- e-stop: on every page, any role ----------
$('#estop').addEventListener('click', async () => {
  try {
    const r = await api('POST', '/api/v1/cell/estop');
    notice(r.aborted.length ? `E-stop: motion and arc stopped; aborted job ${r.aborted.join(', ')}` : 'E-stop: motion and arc stopped');
    refreshCell();
    if (current?.refresh) current.refresh();
  } catch (e) { showError('E-stop', e); }
});

// After an e-stop, a fault or a restart the cell stays stopped until an
// operator resets it (POST /api/v1/cell/reset).
async function resetCell() {
  try {
    const s = await api('POST', '/api/v1/cell/reset', { why: 'reset from the dashboard' });
    if (s?.snapshot) takeSnapshot({ ...s.snapshot, time_ms: Math.max(s.snapshot.time_ms ?? 0, live.snapshot?.time_ms ?? 0) });
    notice('The cell is reset: the e-stop is clear.');
    if (current?.refresh) current.refresh();
  } catch (e) { showError('Resetting the cell', e); }
}

async function refreshCell() {
  try {
    const s = await api('GET', '/api/v1/cell/status');
    takeSnapshot(s.snapshot);
    return { ...s, snapshot: live.snapshot };
  } catch (e) { showError('Cell status', e); return null; }
}

// ---------- router ----------
let current = null;
function go(hash) { if (location.hash !== hash) location.hash = hash; else route(); }
window.addEventListener('hashchange', () => route());

async function route() {
  performance.mark('route');
  if (current?.dispose) current.dispose();
  current = null;
  view.replaceChildren();
  applyRole();
  const hash = location.hash || '#/jobs';
  if (!session.get() && hash !== '#/login') { go('#/login'); return; }
  for (const a of document.querySelectorAll('#nav a')) a.classList.toggle('active', hash.startsWith(a.getAttribute('href')));
  if (session.get()) live.connect();
  let m;
  if (hash === '#/login') current = loginView();
  else if (hash === '#/cell') current = cellView();
  else if (hash === '#/jobs') current = jobsView();
  else if (hash === '#/new') current = newJobView();
  else if ((m = hash.match(/^#\/jobs\/(\d+)$/))) current = jobView(Number(m[1]));
  else { view.append(h('p', { text: `No page ${esc(hash)}.` }), h('a', { href: '#/jobs', text: 'Go to the jobs' })); }
}

// ---------- login ----------
function loginView() {
  live.close();
  const err = h('p', { class: 'ro-note', 'data-testid': 'login-error' });
  const form = h('form', { class: 'stack panel login', onsubmit: async (e) => {
    e.preventDefault();
    err.textContent = '';
    const fd = new FormData(form);
    try {
      const u = await api('POST', '/api/v1/login', { name: fd.get('name'), password: fd.get('password') }, { noRedirect: true });
      session.set(u);
      go('#/cell');
    } catch (ex) { err.textContent = `${ex.message}`; }
  } },
  h('h1', { text: 'Log in to the cell' }),
  h('label', {}, 'User', h('input', { name: 'name', autocomplete: 'username', required: true })),
  h('label', {}, 'Password', h('input', { name: 'password', type: 'password', autocomplete: 'current-password', required: true })),
  h('button', { class: 'primary', type: 'submit', text: 'Log in' }), err);
  view.append(form);
  return {};
}

// ---------- cell ----------
function yesno(v, on = 'on', off = 'off', cls = 'on') { return badge(v ? on : off, v ? cls : ''); }

function cellPanels(s) {
  const m = s.motion ?? {}, t = s.torch ?? {}, sc = s.scanner ?? {}, p = m.position ?? {};
  // Each device with how the daemon reaches it (serial, pty, socket, shim
  // URL; simulated or not) and, when it is down, why.
  const devices = s.devices ?? {};
  const dev = (key, name, ok, why) => {
    const d = devices[key];
    const link = !d ? null : d.link === 'sim' ? 'simulated in the daemon' : d.simulated ? `simulated, over ${d.link}` : d.link;
    return [h('dt', { text: name }), h('dd', { 'data-testid': `device-${key}` },
      badge(ok ? 'connected' : 'disconnected', ok ? 'ok' : 'bad'), link ? badge(link, d.simulated ? 'info' : '') : null,
      d?.detail ? h('div', { class: 'muted small', text: d.detail }) : null,
      !ok && why ? h('div', { class: 'small', 'data-testid': `device-${key}-why`, text: why }) : null)];
  };
  return [
    h('section', { class: 'panel', 'data-testid': 'devices' }, h('h2', { text: 'Devices' }),
      h('dl', { class: 'kv' }, ...dev('motion', 'Motion', m.connected, m.alarm), ...dev('torch', 'PTA torch bridge', t.connected, t.fault),
        ...dev('scanner', 'Scanner', sc.connected, null), h('dt', { text: 'Cell' }), h('dd', { 'data-testid': 'cell-kind', text: s.kind || '—' }),
        h('dt', { text: 'E-stop' }), h('dd', {}, yesno(s.estop, 'LATCHED', 'clear', 'bad'),
          s.estop ? h('button', { type: 'button', class: 'primary', 'data-testid': 'reset', disabled: !session.canOperate(),
            style: 'margin-left:10px', onclick: () => resetCell(), text: 'Reset e-stop' }) : null),
        h('dt', { text: 'Clearance unit' }), h('dd', { text: s.clearance_unit ?? '—' }),
        h('dt', { text: 'Deposition armed' }), h('dd', {}, yesno(s.deposition_armed, 'armed', 'no')))),
    h('section', { class: 'panel', 'data-testid': 'motion' }, h('h2', { text: 'Motion' }),
      h('dl', { class: 'kv' },
        h('dt', { text: 'State' }), h('dd', { 'data-testid': 'motion-state', text: m.state ?? '—' }),
        ...['x', 'y', 'z'].flatMap((k) => [h('dt', { text: k.toUpperCase() }), h('dd', { class: 'mono', 'data-testid': `pos-${k}`, text: `${fmt(p[k])} mm` })]),
        ...['a', 'b'].flatMap((k) => [h('dt', { text: `${k.toUpperCase()} (${k === 'a' ? 'yaw' : 'pitch'})` }), h('dd', { class: 'mono', 'data-testid': `pos-${k}`, text: `${fmt(p[k])}°` })]),
        h('dt', { text: 'Feed' }), h('dd', { text: `${fmt(m.feed_mm_per_min, 0)} mm/min` }),
        h('dt', { text: 'Spindle' }), h('dd', { 'data-testid': 'spindle', text: `${fmt(m.spindle_rpm, 0)} rpm` }),
        h('dt', { text: 'Program' }), h('dd', { text: s.program ?? '—' }),
        h('dt', { text: 'Program line' }), h('dd', { 'data-testid': 'program-line', text: m.program_line ?? '—' }),
        h('dt', { text: 'Buffer' }), h('dd', { text: `${fmt((m.buffer_fill ?? 0) * 100, 0)} %` }),
        h('dt', { text: 'Alarm' }), h('dd', { text: m.alarm ?? 'none' }))),
    h('section', { class: 'panel', 'data-testid': 'torch' }, h('h2', { text: 'PTA torch' }),
      h('dl', { class: 'kv' },
        h('dt', { text: 'Arc current' }), h('dd', { 'data-testid': 'arc' }, yesno(t.arc)),
        h('dt', { text: 'Pilot arc' }), h('dd', {}, yesno(t.pilot)),
        h('dt', { text: 'Powder gas' }), h('dd', {}, yesno(t.powder)),
        h('dt', { text: 'Current set-point' }), h('dd', { text: `${fmt(t.current_a, 1)} A (code ${t.current_code ?? '—'})` }),
        h('dt', { text: 'Gas set-point' }), h('dd', { text: `${fmt(t.gas_l_per_min, 2)} l/min (code ${t.gas_code ?? '—'})` }),
        h('dt', { text: 'Bridge watchdog' }), h('dd', { 'data-testid': 'watchdog' }, yesno(t.watchdog_tripped, 'TRIPPED: relays dropped', 'armed', 'bad')))),
  ];
}

function cellView() {
  const grid = h('div', { class: 'grid cols-3', 'data-testid': 'cell-panels' });
  const running = h('p', { class: 'muted' });
  const calibration = h('section', { class: 'panel', 'data-testid': 'calibration', style: 'margin-top:16px' },
    h('h2', { text: 'Calibration' }), h('p', { class: 'muted', text: 'Loading…' }));
  view.append(h('h1', { text: 'Cell' }), running, grid, calibration);
  const draw = (s) => grid.replaceChildren(...cellPanels(s));
  // What the next scan is merged with (thesis §3.2.2); new calibrations
  // come from measurements through POST /api/v1/cell/calibration. A daemon
  // without a cell (`hardware: none`) has none to show.
  const showCalibration = () => api('GET', '/api/v1/cell/calibration').then((c) => {
    const u = c.in_use, v3 = (v) => v.map((x) => fmt(x, 3)).join(', ');
    const m = u.machine_from_scanner;
    const what = u.version === 'sim-default' ? 'the simulated scanner\'s own'
      : u.version === 'uncalibrated' ? 'none stored yet: the [table] config and the default scanner pose' : 'stored';
    calibration.replaceChildren(h('h2', { text: 'Calibration' }),
      h('dl', { class: 'kv' },
        h('dt', { text: 'In use' }), h('dd', { 'data-testid': 'calibration-version' }, badge(u.version, 'info'), ` ${what}`),
        h('dt', { text: 'Scanner origin in F0' }), h('dd', { class: 'mono', text: `${v3([m[0][3], m[1][3], m[2][3]])} mm` }),
        h('dt', { text: 'Yaw axis (A)' }), h('dd', { class: 'mono', text: `through ${v3(u.t_alpha)} mm, along ${v3(u.yaw_axis)}` }),
        h('dt', { text: 'Pitch axis (B)' }), h('dd', { class: 'mono', text: `through ${v3(u.t_beta)} mm, along ${v3(u.pitch_axis)}` }),
        h('dt', { text: 'Newest stored' }), h('dd', { text: c.stored ? `${c.stored.version} by ${c.stored.created_by}, ${age(c.stored.created_at)}` : 'none' })));
  }, (e) => calibration.replaceChildren(h('h2', { text: 'Calibration' }), h('p', { class: 'muted', text: `No calibration: ${e.message}` })));
  refreshCell().then((s) => {
    if (!s) return;
    draw(s.snapshot);
    if (s.hardware === 'none') calibration.replaceChildren(h('h2', { text: 'Calibration' }), h('p', { class: 'muted', text: 'This daemon runs without a cell: no calibration.' }));
    else showCalibration();
    running.textContent = s.running_jobs.length ? `Running: job ${s.running_jobs.join(', ')}` : 'No job is running.';
  });
  let last = 0;
  const onEvent = (ev) => {
    // 10 Hz in, at most 5 redraws a second out: a tablet keeps up.
    if (ev.type === 'cell_status' && performance.now() - last > 200) { last = performance.now(); draw(ev.snapshot); }
  };
  live.handlers.add(onEvent);
  return { dispose: () => live.handlers.delete(onEvent), refresh: () => refreshCell().then((s) => s && draw(s.snapshot)) };
}

// ---------- jobs ----------
function jobsView() {
  const body = h('tbody');
  const filter = h('select', { 'aria-label': 'Filter by state', onchange: () => load() },
    ...['', 'created', 'running', 'awaiting_approval', 'paused', 'failed', 'interrupted', 'printed', 'aborted']
      .map((s) => h('option', { value: s, text: s || 'all states' })));
  view.append(h('div', { class: 'row' }, h('h1', { text: 'Jobs' }), filter,
    session.canOperate() ? h('a', { class: 'button primary', href: '#/new', text: 'New job' }) : h('span', { class: 'ro-note', text: 'viewer: read only' })),
  h('div', { class: 'panel' }, h('table', { 'data-testid': 'jobs' },
    h('thead', {}, h('tr', {}, ...['#', 'Name', 'State', 'By', 'Age'].map((t) => h('th', { text: t })))), body)));
  let jobs = [];
  const draw = () => body.replaceChildren(...(jobs.length ? jobs.map((j) => h('tr', { class: 'clickable', onclick: () => go(`#/jobs/${j.id}`) },
    h('td', {}, h('a', { href: `#/jobs/${j.id}`, text: j.id })), h('td', { text: j.name }),
    h('td', {}, badge(j.state, stateClass(j.state))), h('td', { text: j.created_by }),
    h('td', { title: j.created_at, text: age(j.created_at) }))) : [h('tr', {}, h('td', { colspan: 5, class: 'muted', text: 'No jobs yet.' }))]));
  async function load() {
    try {
      const q = filter.value ? `?state=${encodeURIComponent(filter.value)}` : '';
      jobs = await api('GET', `/api/v1/jobs${q}`);
      draw();
    } catch (e) { showError('Loading the jobs', e); }
  }
  load();
  const onEvent = (ev) => { if (ev.type === 'job_created' || ev.type === 'job_transition') load(); };
  live.handlers.add(onEvent);
  const timer = setInterval(draw, 10000);
  return { dispose: () => { live.handlers.delete(onEvent); clearInterval(timer); }, refresh: load };
}

// The parameters a job may carry come from the daemon (GET
// /api/v1/job-parameters): key, label, unit, range and the value config.toml
// gives each. Each replaces that config value for this job only.
const unitText = (u) => (u === 'deg' ? '°' : u);

function newJobView() {
  if (!session.canOperate()) {
    view.append(h('p', { class: 'ro-note', text: 'A viewer account cannot create jobs; ask for an operator login.' }));
    return {};
  }
  let params = [];
  const fields = h('div', { class: 'grid cols-2', 'data-testid': 'parameters' }, h('p', { class: 'muted', text: 'Loading the job parameters…' }));
  const form = h('form', { class: 'stack panel', 'data-testid': 'new-job', onsubmit: async (e) => {
    e.preventDefault();
    const fd = new FormData(form);
    const values = {};
    for (const p of params) {
      const raw = fd.get(p.key);
      fd.delete(p.key);
      if (raw === null || raw === '') continue; // left empty: config.toml's value
      const v = Number(raw);
      if (!Number.isFinite(v) || v < p.min || v > p.max) {
        showError('Creating the job', new Error(`${p.label} (${p.key}) must be ${p.min} to ${p.max} ${unitText(p.unit)}, not ${raw}`));
        return;
      }
      values[p.key] = v;
    }
    const start = fd.get('start') === 'on';
    fd.delete('start');
    fd.set('parameters', JSON.stringify(values));
    submit.disabled = true;
    try {
      const d = await api('POST', '/api/v1/jobs', fd);
      if (start) await api('POST', `/api/v1/jobs/${d.job.id}/start`, { why: 'started from the dashboard on creation' });
      go(`#/jobs/${d.job.id}`);
    } catch (ex) { showError('Creating the job', ex); } finally { submit.disabled = false; }
  } },
  h('h1', { text: 'New repair job' }),
  h('label', {}, 'Name', h('input', { name: 'name', placeholder: 'e.g. die 4711, worn edge', maxlength: 200 })),
  h('label', {}, h('span', {}, 'Nominal CAD model ', h('span', { class: 'unit', text: '(STL, mm)' })),
    h('input', { name: 'nominal', type: 'file', accept: '.stl,model/stl', required: true })),
  h('h2', { text: 'Parameters of this job (prefilled with the cell\'s configuration)' }),
  fields,
  h('label', { class: 'row' }, h('input', { name: 'start', type: 'checkbox', checked: true, style: 'width:24px;height:24px' }), 'Start scanning right away'));
  const submit = h('button', { class: 'primary', type: 'submit', text: 'Create job', disabled: true });
  form.append(submit);
  view.append(form);
  api('GET', '/api/v1/job-parameters').then((list) => {
    params = list;
    fields.replaceChildren(...list.map((p) => h('label', { title: `replaces ${p.overrides}` },
      h('span', {}, `${p.label} `, h('span', { class: 'unit', text: `(${unitText(p.unit)}, ${p.min} to ${p.max})` })),
      h('input', { name: p.key, type: 'number', value: Number(p.default.toPrecision(6)), min: p.min, max: p.max, step: 'any', inputmode: 'decimal' }))));
    submit.disabled = false;
  }).catch((e) => {
    fields.replaceChildren(h('p', { class: 'ro-note', text: `The job parameters could not be loaded (${e.message}); reload the page.` }));
    showError('Loading the job parameters', e);
  });
  return {};
}

// ---------- one job ----------
const ACTIONS = {
  created: ['start', 'abort'], running: ['pause', 'abort'], awaiting_approval: ['approve', 'abort'],
  paused: ['resume', 'abort'], failed: ['retry', 'abort'], interrupted: ['retry', 'abort'],
  scanned: ['start', 'abort'], aligned: ['start', 'abort'], extracted: ['start', 'abort'],
  prepared: ['start', 'abort'], machined: ['start', 'abort'], printed: [], aborted: [],
};
const STEPS = ['scan', 'align', 'extract', 'prepare', 'machine', 'print'];

/** The first value under a key matching `re` (and passing `ok`), searched
 *  this level first, then nested: report layouts differ between versions. */
function findKey(obj, re, ok = () => true, depth = 0) {
  if (!obj || typeof obj !== 'object' || depth > 6) return undefined;
  for (const [k, v] of Object.entries(obj)) if (re.test(k) && ok(v)) return v;
  for (const v of Object.values(obj)) { const r = findKey(v, re, ok, depth + 1); if (r !== undefined) return r; }
  return undefined;
}
function flatMatrix(m) {
  const flat = Array.isArray(m) ? m.flat(2) : null;
  return flat && flat.length === 16 && flat.every(Number.isFinite) ? flat : null;
}

/** A step of 1, 2 or 5 × 10^k that cuts `range` into at most `most` parts. */
function niceStep(range, most) {
  const raw = range / Math.max(1, most);
  const p = 10 ** Math.floor(Math.log10(raw || 1));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}
const decimalsOf = (step) => Math.max(0, -Math.floor(Math.log10(step) + 1e-9));

/** A plot's canvas sized to its box, with the frame (axes, ticks, labels)
 *  drawn; returns where the data goes. `x`/`y`: { min, max, label, ticks? }. */
function plotFrame(canvas, x, y) {
  const dpr = window.devicePixelRatio || 1;
  const ctx = canvas.getContext('2d');
  const w = canvas.width = Math.round(canvas.clientWidth * dpr), hgt = canvas.height = Math.round(canvas.clientHeight * dpr);
  ctx.clearRect(0, 0, w, hgt);
  const font = 12 * dpr;
  const box = { left: 52 * dpr, right: w - 10 * dpr, top: 22 * dpr, bottom: hgt - 34 * dpr };
  const X = (v) => box.left + ((v - x.min) / (x.max - x.min || 1)) * (box.right - box.left);
  const Y = (v) => box.bottom - ((v - y.min) / (y.max - y.min || 1)) * (box.bottom - box.top);
  ctx.font = `${font}px sans-serif`;
  ctx.strokeStyle = '#93a1b0'; ctx.fillStyle = '#93a1b0'; ctx.lineWidth = dpr;
  ctx.beginPath(); ctx.moveTo(box.left, box.top); ctx.lineTo(box.left, box.bottom); ctx.lineTo(box.right, box.bottom); ctx.stroke();
  const xTicks = x.ticks ?? (() => {
    const step = niceStep(x.max - x.min, Math.max(2, Math.floor((box.right - box.left) / (70 * dpr))));
    const out = [];
    for (let v = Math.ceil(x.min / step - 1e-9) * step; v <= x.max + 1e-9 * step; v += step) out.push({ v, text: (Math.abs(v) < step / 2 ? 0 : v).toFixed(decimalsOf(step)) });
    return out;
  })();
  ctx.textAlign = 'center'; ctx.textBaseline = 'top';
  for (const t of xTicks) {
    const px = X(t.v);
    ctx.beginPath(); ctx.moveTo(px, box.bottom); ctx.lineTo(px, box.bottom + 4 * dpr); ctx.stroke();
    ctx.fillText(t.text, px, box.bottom + 5 * dpr);
  }
  ctx.textBaseline = 'bottom';
  ctx.fillText(x.label, (box.left + box.right) / 2, hgt - 1 * dpr);
  const yStep = niceStep(y.max - y.min, 3);
  ctx.textAlign = 'right'; ctx.textBaseline = 'middle';
  for (let v = y.min; v <= y.max + 1e-9; v += yStep) {
    const py = Y(v);
    ctx.beginPath(); ctx.moveTo(box.left - 4 * dpr, py); ctx.lineTo(box.left, py); ctx.stroke();
    ctx.fillText(String(Number(v.toFixed(decimalsOf(yStep)))), box.left - 6 * dpr, py);
  }
  ctx.save();
  ctx.translate(12 * dpr, (box.top + box.bottom) / 2); ctx.rotate(-Math.PI / 2);
  ctx.textAlign = 'center'; ctx.textBaseline = 'middle';
  ctx.fillText(y.label, 0, 0);
  ctx.restore();
  ctx.textAlign = 'left'; ctx.textBaseline = 'alphabetic';
  return { ctx, dpr, box, X, Y };
}

function legend(ctx, dpr, entries, x0, y0) {
  let x = x0;
  for (const [color, text] of entries) {
    ctx.fillStyle = color; ctx.fillRect(x, y0 - 10 * dpr, 10 * dpr, 10 * dpr);
    ctx.fillStyle = '#c9d1d9'; ctx.fillText(text, x + 14 * dpr, y0);
    x += 14 * dpr + ctx.measureText(text).width + 16 * dpr;
  }
}

/** The residual histogram of an alignment (alignment.json / report.json
 *  `residuals`, mend-geometry's ResidualHistogram): bins of signed
 *  point-to-plane residual in mm, the ICP's inliers and the points its
 *  Tukey kernel rejected stacked apart, the kernel's cut-off dashed. */
const isHistogram = (v) => !!v && typeof v === 'object' && Array.isArray(v.inliers) && Array.isArray(v.outliers)
  && Number.isFinite(v.min_mm) && Number.isFinite(v.bin_width_mm) && v.bin_width_mm > 0;

function drawHistogram(canvas, hg) {
  const n = hg.inliers.length;
  const counts = hg.inliers.map((c, i) => c + (hg.outliers[i] ?? 0));
  let top = 0;
  for (const c of counts) top = Math.max(top, c);
  if (!n || !top) return false;
  const max = hg.min_mm + n * hg.bin_width_mm;
  const { ctx, dpr, box, X, Y } = plotFrame(canvas,
    { min: hg.min_mm, max, label: 'signed point-to-plane residual (mm)' },
    { min: 0, max: top, label: 'points' });
  for (let i = 0; i < n; i++) {
    const x0 = X(hg.min_mm + i * hg.bin_width_mm) + 0.5 * dpr;
    const bw = Math.max(1, X(hg.min_mm + (i + 1) * hg.bin_width_mm) - x0 - 0.5 * dpr);
    const inl = hg.inliers[i], out = hg.outliers[i] ?? 0;
    ctx.fillStyle = '#58a6ff'; ctx.fillRect(x0, Y(inl), bw, box.bottom - Y(inl));
    ctx.fillStyle = '#f0883e'; ctx.fillRect(x0, Y(inl + out), bw, Y(inl) - Y(inl + out));
  }
  if (Number.isFinite(hg.scale_mm) && hg.scale_mm > 0) {
    ctx.strokeStyle = '#d29922'; ctx.setLineDash([4 * dpr, 3 * dpr]);
    for (const v of [-hg.scale_mm, hg.scale_mm]) {
      if (v < hg.min_mm || v > max) continue;
      ctx.beginPath(); ctx.moveTo(X(v), box.top); ctx.lineTo(X(v), box.bottom); ctx.stroke();
    }
    ctx.setLineDash([]);
  }
  legend(ctx, dpr, [['#58a6ff', 'inliers'], ['#f0883e', 'outliers (Tukey weight 0)'], ['#d29922', `cut-off ±${fmt(hg.scale_mm, 3)} mm`]], box.left + 4 * dpr, 14 * dpr);
  return true;
}

function drawLayers(canvas, layers, doneIdx) {
  if (!layers.length) return false;
  const ticksEvery = Math.max(1, Math.ceil(layers.length / 12));
  const ticks = layers.map((l, i) => ({ v: i + 0.5, text: String(i + 1) })).filter((t, i) => i % ticksEvery === 0 || i === layers.length - 1);
  const { ctx, dpr, box, X, Y } = plotFrame(canvas,
    { min: 0, max: layers.length, label: `layer (z ${layers[0].z.toFixed(2)} to ${layers[layers.length - 1].z.toFixed(2)} mm, torch height)`, ticks },
    { min: 0, max: 100, label: '% deposited' });
  let done = 0;
  layers.forEach((l, i) => {
    const frac = doneIdx === null ? 0 : Math.min(1, Math.max(0, (doneIdx - l.first) / Math.max(1, l.last - l.first)));
    if (frac >= 1) done++;
    const x0 = X(i) + 2 * dpr, bw = Math.max(1, X(i + 1) - X(i) - 4 * dpr);
    ctx.fillStyle = '#2b3642'; ctx.fillRect(x0, Y(100), bw, box.bottom - Y(100));
    ctx.fillStyle = frac >= 1 ? '#3fb950' : '#f5a623';
    ctx.fillRect(x0, Y(frac * 100), bw, box.bottom - Y(frac * 100));
  });
  ctx.font = `${12 * dpr}px sans-serif`;
  legend(ctx, dpr, [['#3fb950', `done (${done} of ${layers.length})`], ['#f5a623', 'in progress'], ['#2b3642', 'to do']], box.left + 4 * dpr, 14 * dpr);
  return true;
}

/** Layers of a deposition toolpath: runs of feed vertices at one Z. */
function layersOf(decoded) {
  const { position, rapid } = decoded.buffers, out = [];
  for (let i = 0; i < rapid.length; i++) {
    if (rapid[i] > 0.5) continue;
    const z = position[3 * i + 2], last = out[out.length - 1];
    if (last && Math.abs(last.z - z) < 1e-3) last.last = i; else out.push({ z, first: i, last: i });
  }
  return out;
}

function jobView(id) {
  live.subscribe(`job:${id}`);
  let detail = null, viewer = null, disposed = false;
  const displays = new Map(); // artifact id → decoded
  const head = h('div', { class: 'row' });
  const actions = h('div', { class: 'row', 'data-testid': 'actions' });
  const progress = h('section', { class: 'panel', 'data-testid': 'progress', hidden: true });
  const gate = h('section', { class: 'panel gate', 'data-testid': 'gate', hidden: true });
  const timeline = h('tbody');
  const artifactList = h('tbody');
  const canvas = h('canvas', { class: 'viewer', 'data-testid': 'viewer' });
  const colorbar = h('div', { class: 'colorbar', hidden: true, style: `background:${heatGradientCss()}` });
  const colorLabels = h('div', { class: 'colorbar-labels', hidden: true });
  const layerToggles = h('div', { class: 'layers', 'data-testid': 'layers' });
  const viewNote = h('p', { class: 'muted', 'data-testid': 'viewer-note' });
  const hist = h('canvas', { class: 'plot', 'data-testid': 'histogram' });
  const histNote = h('p', { class: 'muted', text: 'The alignment report is not there yet.' });
  const layersPlot = h('canvas', { class: 'plot', 'data-testid': 'layer-progress' });
  const layersNote = h('p', { class: 'muted', text: 'No deposition program yet.' });
  const verify = h('div', { 'data-testid': 'verification' });

  view.append(head, actions, progress, gate,
    h('div', { class: 'job-layout' },
      h('div', { class: 'grid' },
        h('section', { class: 'panel' }, h('h2', { text: '3D view' }),
          h('div', { class: 'viewer-wrap' }, canvas, colorbar, colorLabels), layerToggles, viewNote),
        h('div', { class: 'grid cols-2' },
          h('section', { class: 'panel' }, h('h2', { text: 'Alignment residuals' }), hist, histNote),
          h('section', { class: 'panel' }, h('h2', { text: 'Deposition layers' }), layersPlot, layersNote))),
      h('div', { class: 'grid' },
        h('section', { class: 'panel' }, h('h2', { text: 'Verification' }), verify),
        h('section', { class: 'panel' }, h('h2', { text: 'Timeline' }), h('table', { 'data-testid': 'timeline' },
          h('thead', {}, h('tr', {}, ...['When / who', 'Change', 'Why'].map((t) => h('th', { text: t })))), timeline)),
        h('section', { class: 'panel' }, h('h2', { text: 'Artifacts' }), h('table', { 'data-testid': 'artifacts' },
          h('thead', {}, h('tr', {}, ...['Kind', 'File', 'Size'].map((t) => h('th', { text: t })))), artifactList)))));

  try { viewer = new JobViewer(canvas); window.mendcell.viewer = viewer; } catch (e) {
    viewNote.textContent = `3D view unavailable: ${e.message} (WebGL is off in this browser).`;
  }

  const json = new Map(); // artifact id → parsed JSON
  async function artifactJson(a) {
    if (!json.has(a.id)) {
      const r = await api('GET', `/api/v1/jobs/${id}/artifacts/${a.id}`, undefined, { raw: true });
      json.set(a.id, await r.json());
    }
    return json.get(a.id);
  }
  async function display(a) {
    if (!displays.has(a.id)) {
      const r = await api('GET', `/api/v1/jobs/${id}/artifacts/${a.id}/display?max_points=150000`, undefined, { raw: true });
      displays.set(a.id, decodeDisplay(await r.arrayBuffer()));
    }
    return displays.get(a.id);
  }
  const latest = (kind) => detail?.artifacts.filter((a) => a.kind === kind).at(-1);

  // Which layers exist and how they look. The nominal is drawn moved onto
  // the scan by the report's machine_from_nominal when there is one.
  const LAYERS = [
    ['merged_scan', 'Merged scan', { color: 0xc9d1d9, size: 1.2 }],
    ['nominal', 'Nominal (aligned)', { color: 0x7d8590, opacity: 0.45 }],
    ['damage', 'Damage heat map', { size: 2.5 }],
    ['deviation_machined_cloud', 'Deviation after milling', { size: 2 }],
    ['deviation_printed_cloud', 'Deviation after deposition', { size: 2 }],
    ['prepared', 'Prepared (milled)', { color: 0x3fb950, opacity: 0.6 }],
    ['deposit', 'Deposit volume', { color: 0xf5a623, opacity: 0.7 }],
    ['mill_program', 'Milling toolpath', { color: 0x58a6ff }],
    ['deposit_program', 'Deposition toolpath', { color: 0xff7b72 }],
  ];
  const shown = new Map();
  let report = null, reportId = null; // report.json (extract) or alignment.json (align)

  async function load3d() {
    if (!viewer) return;
    const rep = latest('report') ?? latest('alignment');
    const wanted = LAYERS.map(([kind]) => latest(kind)).filter(Boolean);
    // Fetch everything at once; add to the scene as it is in.
    const [reportJson] = await Promise.all([
      rep && rep.id !== reportId ? artifactJson(rep).catch((e) => { showError(`Reading ${rep.name}`, e); return null; }) : null,
      ...wanted.map((a) => display(a).catch(() => null)),
    ]);
    if (reportJson) { report = reportJson; reportId = rep.id; }
    if (disposed) return;
    performance.mark('job:fetched');
    const toggles = [];
    for (const [kind, label, opts] of LAYERS) {
      const a = latest(kind);
      if (!a) continue;
      // The nominal is re-placed once the report says where it sits.
      const key = `${kind}:${a.id}:${kind === 'nominal' ? reportId : ''}`;
      if (!shown.has(kind) || shown.get(kind) !== key) {
        try {
          const d = await display(a);
          if (disposed) return;
          const o = { ...opts };
          if (kind === 'nominal') { const m = flatMatrix(findKey(report, /^machine_from_nominal$/, (v) => !!flatMatrix(v))); if (m) o.matrix = m; else o.opacity = 0.9; }
          viewer.add(kind, d, o);
          shown.set(kind, key);
          if (d.header.scalar) {
            // The colour bar belongs to the newest heat map (damage, then the re-scans).
            colorbar.hidden = false; colorLabels.hidden = false;
            const { min, max, unit, name } = d.header.scalar;
            const u = unit ?? '';
            colorbar.title = name;
            colorLabels.replaceChildren(h('span', { text: `${max.toFixed(2)} ${u}` }),
              h('span', { class: 'muted', text: name.replace(/_(mm|um)$/, '').replace(/_/g, ' ') }),
              h('span', { text: `${((min + max) / 2).toFixed(2)} ${u}` }), h('span', { text: `${min.toFixed(2)} ${u}` }));
          }
        } catch (e) { showError(`Showing ${a.name}`, e); continue; }
      }
      // Re-drawn on every job event: keep what the operator switched off.
      const box = h('input', { type: 'checkbox', checked: viewer.isVisible(kind), onchange: () => viewer.setVisible(kind, box.checked) });
      toggles.push(h('label', {}, box, label));
    }
    layerToggles.replaceChildren(...toggles);
    performance.mark('job:added');
    const scan = latest('merged_scan') ? displays.get(latest('merged_scan').id) : null;
    viewNote.textContent = scan ? `Scan: ${scan.header.count.toLocaleString()} of ${scan.header.source_count.toLocaleString()} points shown.` : 'The scan appears here once the part is scanned.';
    // The residual histogram: report.json `alignment.residuals` (extract)
    // or alignment.json `final.residuals` (align).
    if (report) {
      const al = findKey(report, /^(alignment|final)$/, (v) => typeof v === 'object' && !Array.isArray(v)) ?? report;
      const hg = isHistogram(al.residuals) ? al.residuals : findKey(report, /^residuals$/, isHistogram);
      const f = (k, d = 3) => (typeof al[k] === 'number' ? al[k].toFixed(d) : '—');
      const figures = `RMS ${f('rms_mm')} mm, inliers ${typeof al.inlier_fraction === 'number' ? (al.inlier_fraction * 100).toFixed(1) : '—'} %, ${al.iterations ?? '—'} iterations, ${al.converged ? 'converged' : 'not converged'}`;
      if (hg && drawHistogram(hist, hg)) {
        const beyond = (hg.below ?? 0) + (hg.above ?? 0);
        histNote.textContent = `${figures}. Residuals below 0 lie inside the nominal. ${beyond ? `${beyond.toLocaleString()} outliers beyond ±${fmt(-hg.min_mm, 2)} mm (not drawn); ` : ''}${(hg.unmatched ?? 0).toLocaleString()} points without a nominal point within reach.`;
      } else {
        histNote.textContent = `${figures} (this report has no residual histogram: it was made by an older daemon).`;
      }
    }
    updateLive(live.snapshot);
  }

  function updateLive(s) {
    if (!s || !viewer) return;
    const line = s.motion?.program_line;
    const prog = s.job_id === id ? s.program ?? '' : '';
    const key = /deposit/.test(prog) ? 'deposit_program' : /mill/.test(prog) ? 'mill_program' : null;
    const idx = key && line ? viewer.showProgramLine(key, line) : viewer.showProgramLine(null, null);
    // A running program's progress is its line (the step itself reports
    // only that the program started): line N of the program's last.
    const running = detail?.job.state.match(/^running:(machine|print)$/);
    const shownProg = key && latest(key) ? displays.get(latest(key).id) : null;
    if (running && shownProg && line) {
      const lines = shownProg.buffers.line;
      const last = lines.length ? lines[lines.length - 1] : 0;
      if (last > 0) drawProgress({ step: running[1], stage: `program line ${line} of ${last}`, fraction: Math.min(1, line / last) }, true);
    }
    const dep = latest('deposit_program') ? displays.get(latest('deposit_program').id) : null;
    if (dep) {
      const layers = layersOf(dep);
      const printed = detail?.job.state === 'printed';
      layersNote.textContent = key === 'deposit_program' ? `Depositing: program line ${line}` : printed ? `All ${layers.length} layers deposited` : `${layers.length} layers planned`;
      drawLayers(layersPlot, layers, key === 'deposit_program' ? idx : (detail?.job.state === 'printed' ? Infinity : null));
    }
  }

  async function drawGate() {
    const st = detail.job.state;
    if (!st.startsWith('awaiting_approval')) { gate.hidden = true; return; }
    const step = st.split(':')[1];
    const prog = latest(step === 'print' ? 'deposit_program' : 'mill_program');
    const rows = [];
    const add = (k, v) => rows.push(h('dt', { text: k }), h('dd', { text: v }));
    const regions = findKey(report, /^regions$/, Array.isArray);
    if (regions?.length) {
      const sum = regions.reduce((t, r) => t + (typeof r.volume_mm3 === 'number' ? r.volume_mm3 : 0), 0);
      add('Damage', `${sum.toFixed(1)} mm³ in ${regions.length} region${regions.length > 1 ? 's' : ''}`);
    }
    const vol = findKey(report, /^volumes?$/i);
    if (vol && typeof vol === 'object') {
      for (const [k, v] of Object.entries(vol)) {
        if (typeof v !== 'number') continue;
        const [name, unit] = k.endsWith('_mm3') ? [k.slice(0, -4), ' mm³'] : k.endsWith('_mm') ? [k.slice(0, -3), ' mm'] : [k, ''];
        add(`${name.replace(/_/g, ' ')} volume`.replace('volume volume', 'volume'), `${v.toFixed(1)}${unit}`);
      }
    }
    if (typeof vol === 'number') add('Volume', `${vol.toFixed(1)} mm³`);
    if (prog) {
      try {
        const d = await display(prog);
        const p = d.header.program;
        add('Toolpath', prog.name); add('Feed length', `${p.feed_length_mm.toFixed(1)} mm`);
        add('Rapid length', `${p.rapid_length_mm.toFixed(1)} mm`); add('Estimated time', `${duration(p.estimated_time_s)} (lower bound)`);
      } catch (e) { showError('Reading the toolpath', e); }
    } else add('Toolpath', 'not generated yet');
    const v = latest('verify');
    if (v) {
      try {
        const j = await artifactJson(v);
        add('Verification', `digital twin ${j.pass === false ? 'FAILED' : 'passed'}: ${twinFigures(j)}`);
      } catch (e) { showError(`Reading ${v.name}`, e); }
    } else add('Verification', 'none yet (the prepare step proves the programs)');
    const approve = h('button', { class: 'primary', type: 'button', 'data-testid': 'approve', disabled: !session.canOperate(),
      onclick: () => act('approve', `approved from the dashboard after review of the ${step} plan`), text: `Approve ${step === 'print' ? 'deposition' : 'milling'}` });
    gate.replaceChildren(h('h2', { text: `Operator gate: ${step === 'print' ? 'deposition' : 'milling'} waits for approval` }),
      h('dl', { class: 'kv' }, ...rows), h('div', { class: 'row', style: 'margin-top:12px' }, approve,
        session.canOperate() ? null : h('span', { class: 'ro-note', text: 'viewer: only an operator can approve' })));
    gate.hidden = false;
  }

  // The digital twin's figures from verify.json, with their bars.
  function twinFigures(j) {
    const m = j.mill ?? {}, d = j.deposit ?? {};
    const mm = (x) => (typeof x === 'number' ? `${x.toFixed(3)} mm` : '?');
    const parts = [`gouge ${mm(m.max_gouge_mm)} (bar 0.020 mm)`,
      `left above Ip ${mm(m.max_leftover_mm)} (bar ${mm(m.leftover_bar_mm)})`,
      `${m.collisions ?? '?'} collisions`];
    if (typeof d.coverage === 'number') parts.push(`deposit coverage ${(d.coverage * 100).toFixed(2)} % (bar 99 %)`);
    if (typeof d.overfill_mm3 === 'number') parts.push(`overfill ${d.overfill_mm3.toFixed(1)} mm³`);
    if (Array.isArray(j.failures) && j.failures.length) parts.push(`refused: ${j.failures.join('; ')}`);
    return parts.join(', ');
  }

  async function drawVerification() {
    const items = ['verify', 'deviation_machined', 'deviation_printed'].map(latest).filter((a) => a && /\.json$/.test(a.name));
    if (!items.length) { verify.replaceChildren(h('p', { class: 'muted', text: 'No verification yet: the machined and printed steps re-scan and compare.' })); return; }
    const out = [];
    for (const a of items) {
      try {
        const j = await artifactJson(a);
        const pass = findKey(j, /^(pass|passed|ok)$/, (v) => typeof v === 'boolean');
        const rows = ['mean', 'p95', 'max'].map((k) => { const v = findKey(j, new RegExp(`^${k}(_abs)?(_deviation)?(_mm)?$`), (x) => typeof x === 'number'); return typeof v === 'number' ? `${k} ${v.toFixed(3)} mm` : null; }).filter(Boolean);
        const tol = findKey(j, /tolerance/, (x) => typeof x === 'number');
        if (a.kind === 'verify') {
          out.push(h('p', { 'data-testid': 'twin' }, h('b', { text: 'digital twin (mill.nc on the scan, deposit.nc on Ip): ' }),
            pass === undefined ? '' : badge(pass ? 'PASS' : 'FAIL', pass ? 'ok' : 'bad'), ` ${twinFigures(j)}`));
          continue;
        }
        out.push(h('p', {}, h('b', { text: `${a.kind.replace('_', ' ')}${j.against ? ` (against ${j.against})` : ''}: ` }),
          pass === undefined ? '' : badge(pass ? 'PASS' : 'FAIL', pass ? 'ok' : 'bad'),
          ` ${rows.join(', ')}${tol !== undefined ? `; tolerance ${tol} mm` : ''}`));
      } catch (e) { showError(`Reading ${a.name}`, e); }
    }
    verify.replaceChildren(...out);
  }

  // The stages a step has reported so far, in order: done ones ticked, the
  // current one highlighted (a step names its stages as it reaches them).
  let stages = { step: null, names: [] };
  // `transient`: the dashboard's own reading (a program's line), shown as
  // the current stage but not kept among the step's stages.
  function drawProgress(ev, transient = false) {
    progress.hidden = false;
    if (stages.step !== ev.step) stages = { step: ev.step, names: [] };
    // "view 3 of 6" counts up within one stage: one chip for the views.
    const group = ev.stage.replace(/ \d+ of \d+$/, '');
    const names = stages.names.slice();
    const last = names.at(-1);
    if (!last || last.group !== group) names.push({ group, text: ev.stage });
    else names[names.length - 1] = { group, text: ev.stage };
    if (!transient) stages.names = names;
    const pct = Math.round(ev.fraction * 100);
    const chips = names.map((st, i) => badge(`${i < names.length - 1 || ev.fraction >= 1 ? '✓ ' : '▶ '}${st.text}`,
      i < names.length - 1 || ev.fraction >= 1 ? 'ok' : 'info'));
    progress.replaceChildren(h('h2', { text: `Step ${ev.step}: ${ev.stage}` }),
      h('div', { class: 'progress', role: 'progressbar', 'aria-valuenow': pct, 'aria-valuemin': 0, 'aria-valuemax': 100, 'aria-label': `${ev.step}: ${ev.stage}` },
        h('div', { style: `width:${pct}%` })),
      h('div', { class: 'row', 'data-testid': 'stages', style: 'margin-top:8px' }, ...chips, h('span', { class: 'muted', text: `${pct} %` })));
  }

  async function act(action, why) {
    try { detail = await api('POST', `/api/v1/jobs/${id}/${action}`, { why }); draw(); } catch (e) { showError(`${action[0].toUpperCase()}${action.slice(1)}`, e); }
  }

  function draw() {
    const j = detail.job, name = j.state.split(':')[0];
    head.replaceChildren(h('h1', { text: `Job ${j.id}: ${j.name}` }), badge(j.state, stateClass(j.state)),
      h('span', { class: 'muted', text: `created ${age(j.created_at)} by ${j.created_by}` }),
      h('span', { class: 'muted', 'data-testid': 'job-parameters', text: Object.entries(j.parameters).map(([k, v]) => {
        const m = k.match(/^(.*)_(mm|deg)$/);
        return m ? `${m[1].replace(/_/g, ' ')} ${v}${m[2] === 'deg' ? '°' : ` ${m[2]}`}` : `${k} ${v}`;
      }).join(' · ') }));
    const steps = STEPS.map((s) => {
      const done = detail.transitions.some((t) => t.event === 'step_succeeded' && t.from_state === `running:${s}`);
      return badge(s, done ? 'ok' : j.state.endsWith(`:${s}`) ? stateClass(j.state) || 'info' : '');
    });
    const can = session.canOperate();
    actions.replaceChildren(h('div', { class: 'row', 'data-testid': 'steps' }, ...steps), h('span', { style: 'flex:1' }),
      ...(ACTIONS[name] ?? []).map((a) => h('button', { type: 'button', class: a === 'abort' ? 'danger' : a === 'approve' ? 'primary' : '',
        'data-action': a, disabled: !can, onclick: () => act(a, `${a} from the dashboard`), text: a[0].toUpperCase() + a.slice(1) })),
      ...(can ? [] : [h('span', { class: 'ro-note', text: 'viewer: read only (e-stop works)' })]));
    if (name !== 'running') progress.hidden = true;
    timeline.replaceChildren(...detail.transitions.slice().reverse().map((t) => h('tr', {},
      h('td', { title: t.at, class: 'nowrap' }, new Date(t.at).toLocaleTimeString([], { hour12: false }),
        h('br'), h('span', { class: 'muted', text: t.who })),
      h('td', {}, t.from_state ? `${t.from_state} → ` : '', badge(t.to_state, stateClass(t.to_state))),
      h('td', { class: 'wrap', text: t.why }))));
    artifactList.replaceChildren(...detail.artifacts.map((a) => h('tr', {},
      h('td', { text: a.kind }), h('td', {}, h('a', { href: `/api/v1/jobs/${id}/artifacts/${a.id}`, download: a.name, text: a.name })),
      h('td', { text: bytes(a.size) }))));
    Promise.all([load3d().then(() => drawGate()), drawVerification()])
      .then(() => viewer?.flush())
      .then(() => { performance.mark('job:drawn'); if (!disposed) document.body.dataset.jobReady = String(id); });
  }

  async function refresh() {
    try { detail = await api('GET', `/api/v1/jobs/${id}`); performance.mark('job:detail'); if (!disposed) draw(); } catch (e) { showError(`Loading job ${id}`, e); }
  }
  refresh();
  const onEvent = (ev) => {
    if (ev.type === 'step_progress' && ev.job_id === id) drawProgress(ev);
    if (ev.type === 'job_transition' && ev.job_id === id) refresh();
    if (ev.type === 'cell_status') updateLive(ev.snapshot);
  };
  live.handlers.add(onEvent);
  return {
    refresh,
    dispose: () => { disposed = true; delete document.body.dataset.jobReady; live.handlers.delete(onEvent); live.unsubscribe(`job:${id}`); viewer?.dispose(); delete window.mendcell.viewer; },
  };
}

window.mendcell = { api, session }; // for the console and the browser test
route();
